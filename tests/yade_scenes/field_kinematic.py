"""Per-particle fields from the YADE engine on a motion with a known answer (tests/test_fields_end_to_end.py).

Run: python /usr/bin/yade -n -j1 -x field_kinematic.py OUT_DIR DIM
A jittered lattice of non-dynamic spheres (a square in 2D, a cube in 3D; dim given to the engine), each moving at a constant velocity
v0 = L(x0) x0 with a gradient that jumps across the plane x = 0: L_minus for x < 0, L_plus for x > 0, velocity
continuous there (see KINEMATICS). A body's position is x0 + v0 t, so at time t the velocity field of the
current positions is piecewise linear with gradient L (I + L t)^-1 on either side: the test checks the
engine's field_* point data and the VTI grid against that. No vtk/pyvista here (YADE process).
"""
import json
import sys

import numpy as np
from yade import utils

import reftri.yade

#: the two gradients (indices 0 = x, 1 = y); they differ only in the column of x, so v is continuous at x = 0
KINEMATICS = {"L_minus": [[0.0, 0.0, 0.0], [2.0, 0.5, 0.0], [0.0, 0.0, 0.0]],
              "L_plus": [[0.0, 0.0, 0.0], [-1.0, 0.5, 0.0], [0.0, 0.0, 0.0]]}

out = sys.argv[1] if len(sys.argv) > 1 else "field_kinematic_out"
dim = int(sys.argv[2]) if len(sys.argv) > 2 else 2
rng = np.random.default_rng(5)
spacing, radius = 1.0e-2, 0.3e-2
shape = (24, 24) if dim == 2 else (14, 7, 7)
idx = np.stack(np.meshgrid(*[np.arange(k) for k in shape], indexing="ij"), -1).reshape(-1, dim)
x0 = (idx - 0.5 * (np.array(shape) - 1)) * spacing + rng.uniform(-0.2, 0.2, idx.shape) * spacing
Lm = np.array(KINEMATICS["L_minus"])[:dim, :dim]
Lp = np.array(KINEMATICS["L_plus"])[:dim, :dim]
v0 = np.where(x0[:, :1] < 0, x0 @ Lm.T, x0 @ Lp.T)

O.materials.append(FrictMat(young=1e7, poisson=0.3, frictionAngle=0.5, density=2600))
for p, v in zip(x0, v0):
    pos = (p[0], p[1], p[2] if dim == 3 else 0.0)
    b = utils.sphere(pos, radius, fixed=True)
    b.state.vel = (v[0], v[1], v[2] if dim == 3 else 0.0)  # (fixed: every DOF blocked, moved by its velocity)
    O.bodies.append(b)
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb()]),
    InteractionLoop([Ig2_Sphere_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()],
                    [Law2_ScGeom_FrictPhys_CundallStrack()]),
    NewtonIntegrator(damping=0.0),
]
O.dt = 1e-4
edge = 1.5 * spacing
O.engines += [reftri.yade.engine(iterPeriod=40, edge_length=edge, count=200, out=out, seed=3, dim=dim,
                                 exclude_rattlers=False, point_fields=True, field_grid=0.5, overwrite=True)]
O.run(201, True)
reftri.yade.close()
json.dump(dict(KINEMATICS, dim=dim, edge=edge, dt=O.dt, x0=x0.tolist(), v0=v0.tolist()),
          open(out + "/kinematics.json", "w"))  # body id i is row i
print("FIELD_KINEMATIC_DONE", O.iter, len(O.bodies))
