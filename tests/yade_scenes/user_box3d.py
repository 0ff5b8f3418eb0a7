"""A minimal user-style YADE script: 3D spheres in a box (facets) under a moving plate, plus the reftri engine.

Run: python /usr/bin/yade -n -x user_box3d.py OUT_DIR
It is deliberately not ours in style: facet box, a wall plate driven by a TranslationEngine, a clump,
an extra body erased mid-run and another added, gravity.
"""
import sys

from yade import geom, pack, utils

import reftri.yade

out = sys.argv[1] if len(sys.argv) > 1 else "user_box3d_out"
O.materials.append(FrictMat(young=5e6, poisson=0.3, frictionAngle=0.5, density=2600, label="mat"))
box = geom.facetBox((0.5, 0.5, 0.5), (0.5, 0.5, 0.5), wallMask=31)  # open top
O.bodies.append(box)
sp = pack.SpherePack()
sp.makeCloud((0.02, 0.02, 0.02), (0.98, 0.98, 0.7), rMean=0.045, rRelFuzz=0.3, seed=11)
sp.toSimulation(material="mat")
clump_id, _ = O.bodies.appendClumped([sphere((0.5, 0.5, 0.85), 0.04), sphere((0.56, 0.5, 0.85), 0.04)])
plate = O.bodies.append(utils.wall((0, 0, 0.95), axis=2, sense=-1, material="mat"))
O.engines = [
    ForceResetter(),
    InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Facet_Aabb(), Bo1_Wall_Aabb()]),
    InteractionLoop(
        [Ig2_Sphere_Sphere_ScGeom(), Ig2_Facet_Sphere_ScGeom(), Ig2_Wall_Sphere_ScGeom()],
        [Ip2_FrictMat_FrictMat_FrictPhys()],
        [Law2_ScGeom_FrictPhys_CundallStrack()],
    ),
    NewtonIntegrator(gravity=(0, 0, -9.81), damping=0.4),
    TranslationEngine(ids=[plate], translationAxis=(0, 0, -1), velocity=0.5, label="press"),
]
O.dt = 0.5 * utils.PWaveTimeStep()
O.engines += [reftri.yade.engine(iterPeriod=200, edge_length=0.2, count=300, out=out, seed=7)]
O.run(1000, True)
spheres = [b.id for b in O.bodies if isinstance(b.shape, Sphere) and not b.isClumpMember]
O.bodies.erase(spheres[0])  # a user erases a body mid-run ...
O.bodies.append(sphere((0.5, 0.5, 0.9), 0.03, material="mat"))  # ... and adds one
O.run(1000, True)
reftri.yade.close()
print("USER_BOX3D_DONE", O.iter)
