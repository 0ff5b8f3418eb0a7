"""A periodic YADE cell sheared through O.cell.velGrad (L12 = 6 1/s), with the reftri engine (issue 16 item 5).

Run: python /usr/bin/yade -n -j1 -x periodic_shear3d.py OUT_DIR [RATE] [TILT] [SEED] [OUTPUTS]
RATE: velocity (default) or increment. TILT: initial xy tilt of the cell as a fraction of its side (default 0.3:
a tilted cell). 500 spheres made by makeCloud(periodic=True) in a cell compressed to a dense packing by
PeriTriaxController, then sheared at a constant velGrad; the engine records every 100 iterations. At the end the
script prints the volume-weighted mean L over a periodic tiling of the final state (TILING_MEAN), which must
equal velGrad to rounding: the particles' fluctuations are periodic, so their gradient integrates to zero.
"""
import sys

import numpy as np
from yade import pack, utils

import reftri.yade
from reftri.core.periodic import tiling_mean_gradient
from reftri.sim.yade import periodic_cell

out = sys.argv[1] if len(sys.argv) > 1 else "periodic_shear3d_out"
rate = sys.argv[2] if len(sys.argv) > 2 else "velocity"
tilt = float(sys.argv[3]) if len(sys.argv) > 3 else 0.3
seed = int(sys.argv[4]) if len(sys.argv) > 4 else 3
outputs = int(sys.argv[5]) if len(sys.argv) > 5 else 16

O.periodic = True
side = 1.0
O.cell.hSize = Matrix3(side, tilt * side, 0, 0, side, 0, 0, 0, side)
O.materials.append(FrictMat(young=5e6, poisson=0.3, frictionAngle=0.3, density=2600, label="mat"))
sp = pack.SpherePack()
sp.makeCloud((0, 0, 0), (side, side, side), rMean=0.05, rRelFuzz=0.2, periodic=True, num=500, seed=seed)
sp.toSimulation(material="mat")
# makeCloud fills the orthogonal box: map the centres into the tilted cell
for b in O.bodies:
    p = b.state.pos
    b.state.pos = Vector3(p[0] + tilt * p[1], p[1], p[2])
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb()]),
    InteractionLoop([Ig2_Sphere_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()],
                    [Law2_ScGeom_FrictPhys_CundallStrack()]),
    PeriTriaxController(goal=(-2e4, -2e4, -2e4), stressMask=7, maxUnbalanced=0.05, relStressTol=0.05,
                        maxStrainRate=(0.5, 0.5, 0.5), dynCell=True, mass=0.2, label="triax",
                        doneHook="O.pause()"),
    NewtonIntegrator(damping=0.4),
]
O.dt = 0.5 * utils.PWaveTimeStep()
O.run(6000, True)  # compress to a dense packing (stops at the goal, or after 6000 iterations)
O.engines = O.engines[:3] + [NewtonIntegrator(damping=0.2)]
O.cell.velGrad = Matrix3(0, 6.0, 0, 0, 0, 0, 0, 0, 0)
n_shear = int(0.5 / (6.0 * O.dt))  # a shear strain of 0.5
O.engines += [reftri.yade.engine(iterPeriod=max(1, n_shear // outputs), count=1500, out=out, seed=seed + 4, rate=rate,
                                 quantities=("L12", "L21", "L11", "D12", "tr_L"))]
n = O.iter
O.run(n_shear, True)
reftri.yade.close()
x = np.array([b.state.pos for b in O.bodies])
v = np.array([b.state.vel for b in O.bodies])
Lm, V = tiling_mean_gradient(x, v, periodic_cell(O, 3))
print("TILING_MEAN", " ".join(repr(float(v)) for v in Lm.ravel()), "VOLUME", repr(V), repr(O.cell.volume))
print("CELL", " ".join(repr(float(v)) for v in np.array(O.cell.hSize).ravel()))
print("PERIODIC_SHEAR3D_DONE", O.iter - n, len(O.bodies))
