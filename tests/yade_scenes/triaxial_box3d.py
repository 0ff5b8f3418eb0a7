"""A small cuboid triaxial test in YADE with the reftri engine writing tetrahedra (the 3D validation's test scene).

Built the way YADE's own triaxial examples are: spheres from `pack.SpherePack.makeCloud` between six box
walls (`utils.aabbWalls`), a `TriaxialStressController` that first compacts isotropically to the confining
stress without friction, then keeps the lateral walls (x and z) at the confining stress while the top and
bottom walls approach each other at a constant strain rate (stressMask 5). The reftri engine then fires every
`--every` iterations with rate='increment', a `middle` region (the central half in x, the whole height and
depth), D11, D22 and D33 among its quantities, and a persistent set for eq. 14; a PyRunner at the same
iterations writes `boundary.csv` (time, iter, span_x, span_y, span_z: the distances between the inner faces of
opposite walls, raw, at the frame's own time; axial_strain, volumetric_strain compaction positive).

    python /usr/bin/yade -n -j1 -x tests/yade_scenes/triaxial_box3d.py OUT [--n 400] [--strain 0.05] ...

Then `reftri validate OUT` checks D11, D22 and D33 of the run against d ln(span)/dt of the walls.
Measured with 3,000 spheres (11 x 22 x 11 diameters, --strain 0.10 --outputs 50 --count 3000 --persistent 3000,
about 5 min on a busy 2-core machine): sigma_y / sigma_x peaks at 3.1 at 3 % axial strain and softens to 2.5;
compaction to 0.5 % then dilation to -5.1 % volumetric strain at 10 %; middle D22 / wall
rate 1.026, the lateral D11 and D33 1.062 and 1.059 (the exact tiling of the centres 1.070 and 1.054: the
particles touching the walls move with them, README "3D runs"); eq. 14 +0.3 %. No shear band is sought here
(the validation needs rates, not a band); `yade_scripts/triaxial3d.py` is the users' scene.
"""
import argparse
import math
import os
import sys

from yade import O, pack, utils
from yade.wrapper import (Bo1_Box_Aabb, Bo1_Sphere_Aabb, ForceResetter, FrictMat, GlobalStiffnessTimeStepper,
                          Ig2_Box_Sphere_ScGeom, Ig2_Sphere_Sphere_ScGeom, InsertionSortCollider, InteractionLoop,
                          Ip2_FrictMat_FrictMat_FrictPhys, Law2_ScGeom_FrictPhys_CundallStrack, NewtonIntegrator,
                          PyRunner, Sphere, TriaxialStressController)

import reftri
import reftri.yade

ap = argparse.ArgumentParser()
ap.add_argument("out")
ap.add_argument("--n", type=int, default=400, help="spheres")
ap.add_argument("--strain", type=float, default=0.05, help="axial strain at the end")
ap.add_argument("--outputs", type=int, default=25, help="output steps over the loading")
ap.add_argument("--rate", type=float, default=0.5, help="axial strain rate (1/s)")
ap.add_argument("--pressure", type=float, default=1e5, help="confining stress (Pa)")
ap.add_argument("--friction", type=float, default=30.0, help="friction angle during loading (deg)")
ap.add_argument("--count", type=int, default=1500, help="tetrahedra per output step")
ap.add_argument("--persistent", type=int, default=1500, help="persistent tetrahedra")
ap.add_argument("--edge-diameters", type=float, default=5.0)
ap.add_argument("--persistent-edge-diameters", type=float, default=None,
                help="edge of the persistent tetrahedra (default: --edge-diameters)")
ap.add_argument("--seed", type=int, default=1)
ap.add_argument("--aspect", type=float, default=2.0, help="height / width of the initial cloud")
a = ap.parse_args(sys.argv[1:])
os.makedirs(a.out, exist_ok=True)

young, density = 5e7, 2600.0
width = 0.1
mn, mx = (0.0, 0.0, 0.0), (width, a.aspect * width, width)
O.materials.append(FrictMat(young=young, poisson=0.3, frictionAngle=0.0, density=density, label="grains"))
O.materials.append(FrictMat(young=young, poisson=0.3, frictionAngle=0.0, density=0.0, label="walls"))
walls = utils.aabbWalls([mn, mx], thickness=0.0, material="walls")
wall_ids = O.bodies.append(walls)
sp = pack.SpherePack()
volume = width * width * a.aspect * width
r_mean = (0.3 * volume / a.n / (4.0 / 3.0 * math.pi)) ** (1.0 / 3.0)  # a loose cloud (solid fraction 0.3)
sp.makeCloud(mn, mx, rMean=r_mean, rRelFuzz=0.3, num=a.n, seed=a.seed)
sp.toSimulation(material="grains")

triax = TriaxialStressController(
    maxMultiplier=1.0 + 2e4 / young, finalMaxMultiplier=1.0 + 2e3 / young, thickness=0.0, stressMask=7,
    internalCompaction=False, goal1=-a.pressure, goal2=-a.pressure, goal3=-a.pressure,
    wall_left_id=wall_ids[0], wall_right_id=wall_ids[1], wall_bottom_id=wall_ids[2], wall_top_id=wall_ids[3],
    wall_back_id=wall_ids[4], wall_front_id=wall_ids[5], label="triax")
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Box_Aabb()]),
    InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Box_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()],
                    [Law2_ScGeom_FrictPhys_CundallStrack()]),
    GlobalStiffnessTimeStepper(active=True, timeStepUpdateInterval=100, timestepSafetyCoefficient=0.8),
    triax,
    NewtonIntegrator(damping=0.2),
]


def spans():
    """Distances between the inner faces of opposite walls (x, y, z)."""
    out = []
    for lo_id, hi_id, k in ((wall_ids[0], wall_ids[1], 0), (wall_ids[2], wall_ids[3], 1),
                            (wall_ids[4], wall_ids[5], 2)):
        lo, hi = O.bodies[lo_id], O.bodies[hi_id]
        out.append((hi.state.pos[k] - hi.shape.extents[k]) - (lo.state.pos[k] + lo.shape.extents[k]))
    return out


# isotropic compaction without friction, to the confining stress
while True:
    O.run(1000, True)
    unb = utils.unbalancedForce()
    if unb < 0.01 and abs(triax.meanStress + a.pressure) / a.pressure < 0.01:
        break
    if O.iter > 200000:
        raise SystemExit("compaction did not converge")
print(f"TRIAXIAL_BOX3D compacted at iter {O.iter}: spans {spans()}, porosity {triax.porosity:.3f}")

# loading: friction on, lateral walls at the confining stress, top and bottom at a constant strain rate
for m in O.materials:
    m.frictionAngle = math.radians(a.friction) if m.label == "grains" else 0.0
for i in O.interactions:  # existing contacts keep their old friction otherwise
    if hasattr(i.phys, "tangensOfFrictionAngle"):
        i.phys.tangensOfFrictionAngle = math.tan(math.radians(a.friction)) if (
            O.bodies[i.id1].material.label == "grains" and O.bodies[i.id2].material.label == "grains") else 0.0
triax.stressMask = 5
triax.goal1 = triax.goal3 = -a.pressure
triax.goal2 = -a.rate
t_end = a.strain / a.rate
O.run(200, True)  # let the walls reach their speed
dt_est = O.dt
every = max(1, int(round(t_end / a.outputs / dt_est)))
s0 = spans()
H0, V0 = s0[1], s0[0] * s0[1] * s0[2]
x = [b.state.pos for b in O.bodies if isinstance(b.shape, Sphere)]
lo = [min(p[k] for p in x) for k in range(3)]
hi = [max(p[k] for p in x) for k in range(3)]
middle = reftri.Box((lo[0] + 0.25 * (hi[0] - lo[0]), lo[1]), (lo[0] + 0.75 * (hi[0] - lo[0]), hi[1]))
csv = open(os.path.join(a.out, "boundary.csv"), "w")
csv.write("time,iter,span_x,span_y,span_z,axial_strain,volumetric_strain,sigma_x,sigma_y,sigma_z\n")


def boundary_row():
    s = spans()
    st = [triax.stress(triax.wall_right_id)[0], triax.stress(triax.wall_top_id)[1],
          triax.stress(triax.wall_front_id)[2]]
    csv.write(f"{O.time!r},{O.iter},{s[0]!r},{s[1]!r},{s[2]!r},{1 - s[1] / H0!r},"
              f"{1 - s[0] * s[1] * s[2] / V0!r},{st[0]!r},{st[1]!r},{st[2]!r}\n")
    csv.flush()


def scalars():
    s = spans()
    return {"span_x": s[0], "span_y": s[1], "span_z": s[2], "axial_strain": 1 - s[1] / H0,
            "volumetric_strain": 1 - s[0] * s[1] * s[2] / V0}


O.engines = O.engines + [  # both fire at once (the engine's priming frame) and then at the same iterations
    PyRunner(command="boundary_row()", iterPeriod=every, initRun=True, label="bnd"),
    reftri.yade.engine(iterPeriod=every, edge_diameters=a.edge_diameters, count=a.count, out=a.out, rate="increment",
                       regions={"middle": middle}, scalars=scalars, seed=a.seed,
                       quantities=("D11", "D22", "D33", "D12", "D13", "D23", "tr_L", "gdot_max"),
                       persistent_count=a.persistent, persistent_edge_diameters=a.persistent_edge_diameters),
]
O.run(every * a.outputs, True)
reftri.yade.close()
csv.close()
print(f"TRIAXIAL_BOX3D_DONE iter {O.iter}, {a.outputs} output steps of {every} iterations, spans {spans()}")
