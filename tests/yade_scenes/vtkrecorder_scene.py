"""A YADE run recorded by VTKRecorder, for the dump post-hook (tests/test_yade_vtk.py).

Run: python /usr/bin/yade -n -j1 -x vtkrecorder_scene.py OUT_DIR
96 spheres on a jittered plane lattice (z blocked: a 2D scene), too far apart to touch, moving in the
homogeneous field v = L x (L11 = 0, L12 = 0.2, L21 = 0, L22 = -0.1 1/s), no gravity, no damping; one facet
far away. Recorded every 50 iterations (O.dt = 1e-4 s, fixed) by
- VTKRecorder 'full-': spheres, velocity, id, coordNumber (and facets: a mesh file beside the spheres);
- VTKRecorder 'pos-': spheres only (positions and radii);
and by the reftri engine itself (OUT/engine), with the same options as the post-hook run in the test.
"""
import sys

import numpy as np
from yade import utils

import reftri.yade

out = sys.argv[1] if len(sys.argv) > 1 else "vtkrecorder_out"
rng = np.random.default_rng(4)
L = np.array([[0.0, 0.2], [0.0, -0.1]])
for i in range(12):
    for j in range(8):
        x = np.array([0.01 * i, 0.01 * j]) + rng.uniform(-0.002, 0.002, 2)
        b = O.bodies.append(utils.sphere((x[0], x[1], 0.0), 0.0025))
        O.bodies[b].state.blockedDOFs = "z"
        v = L @ x
        O.bodies[b].state.vel = (v[0], v[1], 0.0)
O.bodies.append(utils.facet([(1, 1, 0), (1.1, 1, 0), (1, 1.1, 0)]))
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb()]),
    InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()],
                    [Law2_ScGeom_FrictPhys_CundallStrack()]),
    NewtonIntegrator(damping=0.0),
    VTKRecorder(fileName=out + "/vtk/full-", recorders=["spheres", "velocity", "id", "coordNumber", "facets"],
                iterPeriod=50),
    VTKRecorder(fileName=out + "/vtk/pos-", recorders=["spheres"], iterPeriod=50),
    reftri.yade.engine(iterPeriod=50, edge_length=0.03, count=200, out=out + "/engine", seed=3,
                       exclude_rattlers=False, worker="inline"),
]
O.dt = 1e-4
O.run(401, True)
reftri.yade.close()
print("REFTRI-VTK-DONE dt", O.dt)
