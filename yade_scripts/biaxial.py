"""Plane-strain biaxial compression of a dense polydisperse packing of elongated grains or disks (YADE).

This is the validation scene of the reference-triangle method (Fu & Dafalias
2011, sec. 3.1; method.md sec. 6). It is physics only: the measurement engine
(``reftri.yade.engine``) is added with one line when ``import reftri.yade``
works and ``--no-reftri`` is not given.

Run (from the repository root)::

    python /usr/bin/yade -n -j1 -x yade_scripts/biaxial.py                 # default: 1200 clumps to 15 %
    python /usr/bin/yade -n -j1 -x yade_scripts/biaxial.py --grains disks  # 3000 disks (an X of two bands)
    python /usr/bin/yade -n -j1 -x yade_scripts/biaxial.py --n 300 --strain 0.03 --outputs 10   # quick (CI)

Every option can also be given as an environment variable ``REFTRI_<NAME>``
(``REFTRI_N=300``, ``REFTRI_STRAIN=0.03``, ``REFTRI_OUT=...``); the command line
wins over the environment.

What the scene does
-------------------
* Particles (default ``--grains clumps``): N = 1200 elongated grains, each a YADE
  clump of 3 equal disks in a row, width/length 1/2 (``--clump-n``,
  ``--clump-aspect``), long axes within +-20 deg of horizontal (``--clump-angle``):
  the analogue of the paper's ellipses (aspect ratio 1/3, horizontal bedding).
  ``--grains disks``: N = 3000 single disks. Disks are YADE spheres with centres
  in the plane z = 0 and ``blockedDOFs='zXY'`` (no z translation, rotation about
  z only; clumps and members alike). Disk (clump width) diameters are uniform in
  [d50*(1-fuzz), d50*(1+fuzz)] (default d50 = 0.24 mm as in the paper, fuzz =
  1/3, i.e. 0.16-0.32 mm). Mass and rotational inertia are those of spheres of
  density rho (a clump's: of its members). Linear elastic-frictional contacts (FrictMat,
  Cundall-Strack law), stiffness level kappa = kn/(p*depth) ~ E/(2p) (1000 by
  default), interparticle friction angle 35 deg, local (non-viscous) damping.
* 2D stresses: a force F acting on a boundary of length L is a stress
  F / (L * depth) with the out-of-plane depth = d50 (a slab one mean diameter
  thick). All stresses are in Pa, compression positive.
* Preparation: shrunk disks placed at random (area fraction 0.45) in a box of
  aspect ratio ``--aspect`` (height/width, default 2) that full-size disks fill
  to 0.82; the disks are grown to full size in 5000 steps (walls may only
  retreat meanwhile), then the four rigid walls compact the packing isotropically
  to the confining stress p (100 kPa) under stress servo control, all with
  FRICTIONLESS contacts (densest random packing: area fraction ~0.835, void ratio
  ~0.20); contact stiffnesses are reset to the final radii, the friction is
  raised to 35 deg on materials and existing contacts, the side walls are
  replaced by the flexible boundary below, and the specimen is re-equilibrated
  at p (platens servo-controlled). Local damping 0.2 during preparation,
  ``--damping`` (0.2) during shear.
* Shear: top and bottom platens (rigid, infinite YADE walls) move toward each
  other at constant speed v_bc each; v_bc is set from the inertial number
  I = (2 v_bc/H0) d50 sqrt(rho/p) (default 1e-3, quasi-static). Simulation time
  and iteration are reset to 0 at the start of shear, so H(t) = H0 - 2 v_bc t.

Boundary conditions and the shear band
--------------------------------------
With rigid side walls and platens that cannot slide, YADE gives a crossed X of
two conjugate bands (about 62 and 114 deg). The paper lets a single band form
by applying the confining pressure to the boundary particles themselves (a
flexible boundary) and by letting the platens move horizontally. This scene
does both and adds a small imperfection; with disks that is still not enough
(an X, see "What was measured with disks"); with elongated grains with a
horizontal bedding, as in the paper, one band forms (see "Elongated grains"):

* Flexible lateral boundary ("membrane"): every ``--membrane-period`` steps
  (20) the outermost disk of each side is found in every height bin (bin height
  = the largest diameter). Their outer edge points, joined to the platen
  surfaces, form a polygon on each side; each polygon edge carries the pressure
  p (force p * edge length * depth along the inward edge normal), split
  half/half to its end disks and applied at the disk centres as permanent
  forces. The net horizontal force per side is exactly p * H * depth and the
  pressure follows the bulging, inclined or stepped boundary.
* Platens free to slide (``--platens free``): the y velocity of each platen is
  imposed (+-v_bc); its x velocity follows the mean x velocity of the disks
  touching it plus a servo correction that drives the net horizontal force on
  it to zero (``--platen-control servo``, every 5 steps). A dynamic free body
  (``--platen-control dynamic``, mass ``--platen-mass``) works too but jitters
  and agitates the specimen (unbalanced force 0.13 instead of 0.06). Platens
  are rigid, do not rotate, and are rough (friction = interparticle friction,
  ``--platen-friction``).
* Imperfection (``--imperfection 0.13 --imperfection-y 0.8``): the disks within
  0.13 W (5 d50 for 3000 disks) of a point on the left side at 0.8 H are made
  frictionless (about 80 of 3000 disks; with clumps, every clump with a member
  inside: about 35 of 1200). A band
  through the specimen at ~55 deg from there runs corner to corner; it nucleates
  there first and carries most of the shear from about the peak to 10-12 %
  axial strain. ``--imperfection 0`` removes it.

What was measured with disks (``--grains disks``, 3000 disks): this boundary does NOT give one dominant
band by 10-15 % axial strain. Plain disks still form an X whose arms start at
the "dead cones" under the rough platens, and the two platens hardly slide
relative to each other (< 0.1 mm while the specimen shortens 2.8 mm), i.e. the
specimen does not choose the two-block mechanism even though it is free to. The
imperfection makes the arm through it (about 125-133 deg, i.e. 47-55 deg from
horizontal, descending to the right) the strongest one from about the peak to
10-12 % (1.4-1.8 times the conjugate direction in the shear-increment direction
scan), but the conjugate arm persists; at 12-15 % the pattern was an X again in
2 of 3 default runs. Tried without success (one band by 15 %): rigid walls;
dynamic free platens; frictionless, 10-deg or one frictionless platen; tilting
the load by 1-5 deg; 10,000 disks; rolling resistance (``--rolling`` 0.1-0.3,
sharper bands, still X); 2-4x slower loading; damping 0.05-0.8; aspect 2.4.
Local damping raises the peak strength (peak sigma1/sigma3 2.9 at damping 0.05,
3.6-3.8 at 0.2, 4.7 at 0.5), as does faster loading (2.95 at I = 2.5e-4).
Also tried (second session, on a copy of this script with Hertz-Mindlin contacts
added), the conditions under which the LIGGGHTS input gives one band: rigid
frictionless walls and platens, Hertz contacts with restitution 0.3, no local
damping, I = 2e-4 (7-10 min a run): one band crossing the specimen in 1 of 4
packings over 5-15 %, spreading out again by 12.5-15 %; the other packings gave
an X, a V or diffuse shear. Softer contacts (E = 1e8, the LIGGGHTS value) or
faster loading (I = 5e-4, 1e-3) gave no band.

Elongated grains (``--grains clumps``, the default): each particle is a YADE clump of ``--clump-n`` equal disks in a
row (minor diameter drawn as the disk diameters above, length = minor diameter / ``--clump-aspect``),
long axes uniform within +-``--clump-angle`` deg of horizontal (horizontal bedding, as the paper's
ellipses), ``blockedDOFs='zXY'`` on clump and members; ``--n`` is then the number of clumps. They are
placed by random sequential addition at area fraction 0.45 (shrunk) and grown homothetically
(``growParticles`` scales the member offsets too). Permanent forces on members are NOT passed on to the
clump, so the membrane forces of the outermost member disks act on their clumps (force + the torque of
the member offset). Areas/area fractions use the exact union area of each clump. The reftri engine sees
one particle per clump (its rattler count adds the members' contacts, a clump has none itself); the
default ``--min-contacts`` keeps every clump as a possible vertex (excluding clumps with fewer than 2
contacts, which are many in the dilating band, left the band under-covered: the middle-portion D22 read
0.75-0.89 of -2 v_bc/H at 6 of the steps while the band formed).
Measured (1200 clumps of 3 disks, aspect 1/2, +-20 deg, with the default imperfection, 1.5-2.5 min on
one core): one band through the imperfection at about 40-60 deg from horizontal (trace 120-140 deg)
carrying the shear from about 4-5 % to 15 % in all 5 seeds tried, the platens sliding relative to each
other by 0.45-0.9 times the shortening (two-block mechanism; disks: < 0.02). Peak sigma1/sigma3 is about
10-11 at 1.8-3 %, i.e. much stronger and more brittle than disks (3.7). 2400 clumps (3.5-6 min): one
clean band in 3 of 5 seeds (cleaner and thinner than with 1200), one dominant band with a weaker
conjugate arm branching off it in one, an X in one (seed 1). Without the imperfection the
pattern was an X or diffuse (2 of 2 seeds); with random (isotropic) clump orientations an X in 1 seed
and a single band with a weaker conjugate arm in another.

Other options: ``--lateral walls`` (rigid side walls, stress servo) and
``--platens fixed`` for the rigid configuration; ``--rolling ETA`` adds rolling
resistance (CohFrictMat moment law, max rolling moment ETA * min(r1,r2) * Fn)
as a proxy for non-circular grains; ``--tilt DEG`` tilts the loading axis
(horizontal platen forces +-tan(DEG) * axial force); ``--prep-cache FILE``
reuses a compacted packing (saved after the frictionless compaction).

Output (into ``--out``, default ``runs/yade_biaxial``)
------------------------------------------------------
* ``boundary.csv``: one row per output step (``--outputs`` intervals over the
  run, plus the initial state), columns = the keys of ``boundary_state()``.
* ``summary.json``: parameters, peak stress ratio and the axial strain at peak,
  minimum volumetric strain (max contraction) and where, final values, timings.
* ``positions/step_XXXX.npz`` with ``--save-positions``: ids, x (N,2),
  v (N,2), radii, time, iter, axial_strain at every output step.

``boundary_state()`` keys (SI units)
------------------------------------
time [s] since shear start (O.time); iter (O.iter, 0 at shear start);
axial_strain = (H0 - H)/H0, compression POSITIVE; H [m] = platen separation
(y_top - y_bot of the platen surfaces); W [m] = A/H, mean specimen width;
v_bc [m/s] = speed of each platen (magnitude); D22_bc [1/s] = -2 v_bc / H
(method.md eq. 17, negative in compression); t_virtual = paper's virtual time
v_bc t / (0.05 H0) (D22_bc_virtual = -1/(10 - t_virtual)); sigma_axial [Pa] =
mean platen force / (W depth); sigma_lat [Pa] = lateral force actually applied
per side / (H depth) (membrane) or side-wall force / (H depth) (walls), mean of
both sides; sigma_ratio = sigma_axial/sigma_lat (sigma1/sigma3);
sin_phi = (sigma_axial - sigma_lat)/(sigma_axial + sigma_lat) (mobilized
friction); p_mean = (sigma_axial + sigma_lat)/2; area [m^2] = specimen area A
(polygon through the outer edges of the boundary disks and the platen surfaces);
vol_strain = A/A0 - 1 (continuum sign: dilation POSITIVE, contraction negative);
ln_area_ratio = ln(A/A0) = ln[(1+e)/(1+e0)] (method.md eq. 14, to compare with the
integral of tr(L)); area_fraction = sum(pi r^2)/A; void_ratio = 1/area_fraction - 1;
x_top, x_bot [m] = horizontal platen displacements since shear start;
unbalanced = YADE unbalanced force ratio.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time as _time

import numpy as np

from yade import O, utils, pack
from yade.wrapper import (CohFrictMat, Ig2_Sphere_Sphere_ScGeom6D, Ip2_CohFrictMat_CohFrictMat_CohFrictPhys,
                          Law2_ScGeom6D_CohFrictPhys_CohesionMoment, FrictMat, ForceResetter, InsertionSortCollider, Bo1_Sphere_Aabb,
                          Bo1_Wall_Aabb, InteractionLoop, Ig2_Sphere_Sphere_ScGeom,
                          Ig2_Wall_Sphere_ScGeom, Ip2_FrictMat_FrictMat_FrictPhys,
                          Law2_ScGeom_FrictPhys_CundallStrack, NewtonIntegrator, PyRunner)
from yade.minieigenHP import Vector3

# ------------------------------------------------------------------ options
# (name, type, default, help); every option is also read from REFTRI_<NAME>.
OPTIONS = [
    ("n", int, 0, "number of grains: clumps with --grains clumps, disks with --grains disks; 0: 1200 clumps or 3000 disks"),
    ("strain", float, 0.15, "axial strain (compression positive) at which shear stops"),
    ("outputs", int, 100, "number of output intervals over the shear phase"),
    ("out", str, "runs/yade_biaxial", "run folder (boundary.csv, summary.json, positions/)"),
    ("friction", float, 35.0, "interparticle friction angle during shear [deg]"),
    ("platen_friction", float, -1.0, "platen friction angle [deg]; <0: same as --friction"),
    ("bottom_friction", float, -1.0, "bottom platen friction angle [deg]; <0: same as --platen-friction"),
    ("pressure", float, 1e5, "confining stress p [Pa]"),
    ("inertial", float, 1e-3, "inertial number I = (2 v_bc/H0) d50 sqrt(rho/p), sets v_bc"),
    ("vbc", float, 0.0, "platen speed v_bc [m/s] (each platen); >0 overrides --inertial"),
    ("aspect", float, 2.0, "initial height/width of the specimen"),
    ("d50", float, 2.4e-4, "mean disk diameter [m]"),
    ("fuzz", float, 1.0 / 3.0, "relative half-width of the uniform diameter distribution"),
    ("young", float, 2e8, "contact modulus E [Pa] (kn = 2 E r1 r2/(r1+r2)); kappa ~ E/(2p)"),
    ("poisson", float, 0.5, "ks/kn"),
    ("density", float, 2650.0, "particle density [kg/m^3] (of spheres)"),
    ("damping", float, 0.2, "NewtonIntegrator local damping"),
    ("dt_safety", float, 0.5, "time step = dt_safety * PWaveTimeStep"),
    ("seed", int, 1, "random seed of the packing"),
    ("lateral", str, "membrane", "lateral boundary: membrane (flexible, paper) or walls (rigid, servo)"),
    ("platens", str, "free", "platens: free (slide horizontally, zero net x force) or fixed"),
    ("platen_control", str, "servo", "free platens: servo (kinematic, x velocity servo-controlled to zero "
     "net horizontal force) or dynamic (free body of mass --platen-mass)"),
    ("platen_mass", float, 0.1, "mass of each platen / total disk mass (--platen-control dynamic)"),
    ("membrane_period", int, 20, "steps between updates of the membrane disks and forces"),
    ("membrane_bin", float, 1.0, "membrane height bin / largest diameter"),
    ("tilt", float, 0.0, "free platens: loading axis tilted by this angle [deg] (horizontal platen forces "
     "+-tan(tilt)*axial force, top pushed +x); 0: zero net horizontal platen force (paper)"),
    ("imperfection", float, 0.13, "radius / specimen width of a disc of frictionless disks touching the left side "
     "(seeds the band); 0: none"),
    ("imperfection_y", float, 0.8, "height of the imperfection centre / H (from the bottom platen)"),
    ("rolling", float, 0.0, "rolling resistance coefficient eta_r (max rolling moment = eta_r min(r1,r2) Fn); "
     "0: none (plain disks)"),
    ("alpha_kr", float, 2.0, "rolling stiffness kr = alpha_kr ks r1 r2 (with --rolling)"),
    ("grains", str, "clumps", "particle shape: clumps (--clump-n equal disks in a row: elongated grains, the "
     "analogue of the paper's ellipses; they form one dominant band) or disks (single spheres: an X of two bands)"),
    ("clump_n", int, 3, "clumps: disks per clump (in a row)"),
    ("clump_aspect", float, 0.5, "clumps: width/length of a clump (minor diameter = disk diameter, drawn as --d50/--fuzz)"),
    ("clump_angle", float, 20.0, "clumps: long axes uniform within +-this angle of horizontal [deg]"),
    ("save_positions", "flag", False, "save positions/step_XXXX.npz at every output step"),
    ("prep_cache", str, "", "npz file: load the compacted packing if it exists, else save it there"),
    ("no_reftri", "flag", False, "do not add the reftri measurement engine"),
    ("edge_diameters", float, -1.0, "reftri: reference triangle edge length in mean particle diameters (reftri's one "
     "unit of triangle size: 2 x the mean radius of the grains at the first output step, a clump counted as the "
     "sphere of its members' volume, 1.44 d50 for a 3-disk clump); <0: the scene's default, an edge of 8 d50 for "
     "clumps (5.5 mean particle diameters) and 6 d50 for disks (6.0), the log prints the exact figure. method.md "
     "sec. 5: 4-6 diameters resolve a band. Disks: 6 lowers the per-step scatter of the middle-portion mean by "
     "about a quarter against 5. Clumps, default run: with edges of 6, 7, 8 d50 (4.2, 4.9, 5.5 mean particle "
     "diameters) the per-step check passed at 93, 94, 94 of 94 steps and eq. 14 at 15 %% was +9.6, +4.6, -0.6 %%"),
    ("edge_length", float, -1.0, "deprecated, use --edge-diameters: the edge in disk diameters d50 (this scene's "
     "old unit; in reftri's own commands --edge-length is a length). Still honoured, with a note giving the "
     "--edge-diameters equivalent"),
    ("count", int, 12000, "reftri: reference triangles per output step for the statistics (with 3000 the "
     "middle-portion mean D22 misses 'within 10 %% of -2 v_bc/H or inside the 95 %% CI' at 1-3 of 94 steps, "
     "with 6000 at about one; see README)"),
    ("vtu_count", int, 3000, "reftri: of which this many (a random subset) are written to each VTU; 0: all"),
    ("rate", str, "increment", "reftri: L from position increments between output steps (increment, "
     "method.md sec. 2) or from velocities (velocity)"),
    ("mode", str, "resample", "reftri: fresh triangles every output step (resample: independent queries, "
     "the statistics) or triangles attached to the same disks (persistent)"),
    ("persistent_count", int, 20000, "reftri: also follow this many persistent triangles with their time "
     "integrals (eq. 14-16), in OUT/persistent/; 0: none. Eq. 14 on a material box from 3,000 of them scatters "
     "by 7 %% from sample to sample (a shear band makes the triangles' area changes very unequal); 20,000 by "
     "under 3 %%"),
    ("persistent_vtu_every", int, 10, "reftri: write the persistent triangles' VTU every this many output steps "
     "(and the last)"),
    ("min_contacts", int, -1, "reftri: grains with fewer contacts (YADE's real interactions; a clump's members') "
     "are rattlers and carry no triangle vertex; 0: every grain may; -1: 0 for clumps (elongated grains in the "
     "dilating band have few contacts: excluding them left the band under-covered and the middle-portion D22 "
     "read 0.75-0.89 of the boundary value while the band formed), 2 for disks"),
    ("middle", float, 0.5, "reftri: width fraction of the 'middle' statistics region (central, full height)"),
    ("worker", str, "process", "reftri: tracker in a worker process (process) or in YADE's thread (inline)"),
    ("overwrite", "flag", False, "reftri: a run folder that holds an earlier run is refused unless --overwrite, "
     "which removes that run's files first"),
    ("quiet", "flag", False, "less printing"),
]


def parse_args(argv=None):
    """Options from the command line (args after the script name) and REFTRI_* env vars."""
    ap = argparse.ArgumentParser(prog="biaxial.py", description=__doc__.split("\n")[0])
    for name, typ, default, hlp in OPTIONS:
        env = os.environ.get("REFTRI_" + name.upper())
        flag = "--" + name.replace("_", "-")
        if typ == "flag":
            d = default if env is None else env.strip().lower() in ("1", "true", "yes", "on")
            ap.add_argument(flag, action="store_true", default=d, help=hlp)
        else:
            d = default if env is None else typ(env)
            ap.add_argument(flag, type=typ, default=d, help=f"{hlp} (default {d})")
    a = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if a.lateral not in ("membrane", "walls"):
        ap.error("--lateral must be membrane or walls")
    if a.platen_control not in ("servo", "dynamic"):
        ap.error("--platen-control must be servo or dynamic")
    if a.platens not in ("free", "fixed"):
        ap.error("--platens must be free or fixed")
    if a.grains not in ("disks", "clumps"):
        ap.error("--grains must be disks or clumps")
    if a.n <= 0:
        a.n = 1200 if a.grains == "clumps" else 3000
    if a.min_contacts < 0:
        a.min_contacts = 0 if a.grains == "clumps" else 2
    a.edge_d50 = None  # the deprecated --edge-length (in d50): honoured, converted when the engine is added
    if a.edge_length > 0:
        if a.edge_diameters > 0:
            ap.error("--edge-length (deprecated, in d50) and --edge-diameters: give only --edge-diameters")
        a.edge_d50 = a.edge_length
    elif a.edge_diameters <= 0:
        a.edge_d50 = 8.0 if a.grains == "clumps" else 6.0  # the scene's default edge (numbers kept)
    if a.platen_friction < 0:
        a.platen_friction = a.friction
    if a.bottom_friction < 0:
        a.bottom_friction = a.platen_friction
    return a


# ------------------------------------------------------------------ scene
class Biaxial:
    """The scene: construction, controllers (called from PyRunners) and measurements."""

    def __init__(self, args):
        self.a = args
        self.p = args.pressure
        self.d50 = args.d50
        self.depth = args.d50            # out-of-plane thickness used for 2D stresses
        self.out = args.out
        self.walls = {}                  # 'left','right','bottom','top' -> body id
        self.grain_ids = []
        self.owner = None                # clumps: body id of the clump of each grain (member disk)
        self.perm = set()                # ids currently carrying membrane forces
        self.lat_force = [0.0, 0.0]      # applied |Fx| on left, right (membrane)
        self.shearing = False
        self.growing = False
        self.servo_axes = ()             # walls under stress control
        self.rows = []
        self.ref = {}

    # ---------------------------------------------------------- building
    def log(self, *msg):
        if not self.a.quiet:
            print("[biaxial]", *msg, flush=True)

    def materials(self):
        a = self.a
        if a.rolling > 0:   # rolling resistance: moment law switched on after compaction
            self.mat_g = O.materials.append(CohFrictMat(young=a.young, poisson=a.poisson, frictionAngle=0.0,
                                                        density=a.density, isCohesive=False,
                                                        momentRotationLaw=False, etaRoll=a.rolling,
                                                        alphaKr=a.alpha_kr, label="grains"))
        else:
            self.mat_g = O.materials.append(FrictMat(young=a.young, poisson=a.poisson, frictionAngle=0.0,
                                                     density=a.density, label="grains"))
        self.mat_w = O.materials.append(FrictMat(young=a.young, poisson=a.poisson, frictionAngle=0.0,
                                                 density=a.density, label="walls"))

    PHI_BOX = 0.82     # area fraction of full-size disks in the initial box
    PHI_CLOUD = 0.45   # area fraction of the random cloud (disks shrunk, then grown)

    def make_cloud(self):
        """Random non-overlapping disks, shrunk so that they fill PHI_CLOUD of a box that
        full-size disks would fill to PHI_BOX. Returns (centres (n,2), radii, W, H, growth)."""
        a = self.a
        rm = a.d50 / 2.0
        area = a.n * math.pi * rm ** 2 * (1.0 + a.fuzz ** 2 / 3.0) / self.PHI_BOX
        W = math.sqrt(area / a.aspect)
        H = a.aspect * W
        shrink = math.sqrt(self.PHI_CLOUD / self.PHI_BOX)
        sp = pack.SpherePack()
        n = sp.makeCloud((0, 0, 0), (W, H, 0), rMean=rm * shrink, rRelFuzz=a.fuzz, num=a.n, seed=a.seed)
        if n < a.n:
            self.log(f"warning: makeCloud placed {n} of {a.n} disks")
        c = np.array([[s[0][0], s[0][1]] for s in sp])
        r = np.array([s[1] for s in sp])
        return c, r, W, H, 1.0 / shrink

    def clump_offsets(self, r, theta):
        """Member offsets (n,2) of a clump of n disks of radius r in a row at angle theta."""
        a = self.a
        n = a.clump_n
        s = 0.0 if n < 2 else (2.0 * r / a.clump_aspect - 2.0 * r) / (n - 1)
        k = np.arange(n) - 0.5 * (n - 1)
        return np.c_[k * s * math.cos(theta), k * s * math.sin(theta)]

    @staticmethod
    def union_area(r, s, n):
        """Area of n equal disks of radius r in a row at centre spacing s (exact for any s: the part of disk k+1
        inside disks k-1, k-2, ... lies inside disk k, so each added disk adds pi r^2 - lens(s))."""
        a = math.pi * r * r
        if s < 2 * r:
            lens = 2 * r * r * math.acos(s / (2 * r)) - 0.5 * s * math.sqrt(4 * r * r - s * s)
        else:
            lens = 0.0
        return n * a - (n - 1) * lens

    def make_clump_cloud(self):
        """Random sequential addition of shrunk, non-overlapping clumps (long axes within +-clump_angle
        of horizontal) in a box that full-size clumps fill to PHI_BOX. Returns (member centres (m,2),
        member radii (m,), owner index (m,), W, H, growth)."""
        a = self.a
        rng = np.random.default_rng(a.seed)
        nc = a.n
        d = a.d50 * (1.0 + a.fuzz * (2.0 * rng.random(nc) - 1.0))
        d = d[np.argsort(-d)]                 # large first: RSA places them more easily
        n = a.clump_n
        sp = lambda r: 0.0 if n < 2 else (2.0 * r / a.clump_aspect - 2.0 * r) / (n - 1)
        area = sum(self.union_area(0.5 * x, sp(0.5 * x), n) for x in d) / self.PHI_BOX
        W = math.sqrt(area / a.aspect)
        H = a.aspect * W
        for phi_cloud in (self.PHI_CLOUD, 0.40, 0.35, 0.30):
            shrink = math.sqrt(phi_cloud / self.PHI_BOX)
            cell = a.d50 * (1.0 + a.fuzz) * shrink
            grid = {}
            cs, rs, ow = [], [], []
            ok = True
            for ic, dc in enumerate(d):
                r = 0.5 * dc * shrink
                placed = False
                for _ in range(2000):
                    th = math.radians(a.clump_angle) * (2.0 * rng.random() - 1.0)
                    off = self.clump_offsets(r, th)
                    ext = np.abs(off).max(axis=0) + r
                    cx = ext[0] + (W - 2 * ext[0]) * rng.random()
                    cy = ext[1] + (H - 2 * ext[1]) * rng.random()
                    pts = off + (cx, cy)
                    clash = False
                    for (px, py) in pts:
                        gi, gj = int(px / cell), int(py / cell)
                        for di in (-1, 0, 1):
                            for dj in (-1, 0, 1):
                                for (qx, qy, qr) in grid.get((gi + di, gj + dj), ()):
                                    if (px - qx) ** 2 + (py - qy) ** 2 < (r + qr) ** 2:
                                        clash = True
                                        break
                                if clash:
                                    break
                            if clash:
                                break
                        if clash:
                            break
                    if not clash:
                        for (px, py) in pts:
                            grid.setdefault((int(px / cell), int(py / cell)), []).append((px, py, r))
                            cs.append((px, py))
                            rs.append(r)
                            ow.append(ic)
                        placed = True
                        break
                if not placed:
                    ok = False
                    break
            if ok:
                break
            self.log(f"clump cloud at area fraction {phi_cloud} failed at clump {ic}; retrying looser")
        return np.array(cs), np.array(rs), np.array(ow), W, H, 1.0 / shrink

    def add_grains(self, c, r, owner=None):
        if owner is None:
            for (x, y), rad in zip(c, r):
                b = utils.sphere((float(x), float(y), 0.0), float(rad), material=self.mat_g)
                b.state.blockedDOFs = "zXY"
                self.grain_ids.append(O.bodies.append(b))
        else:
            owner = np.asarray(owner)
            self.owner = np.empty(len(owner), dtype=np.int64)
            self.clump_ids = []
            for k in np.unique(owner):
                idx = np.flatnonzero(owner == k)
                cid, mids = O.bodies.appendClumped(
                    [utils.sphere((float(c[j, 0]), float(c[j, 1]), 0.0), float(r[j]), material=self.mat_g)
                     for j in idx])
                O.bodies[cid].state.blockedDOFs = "zXY"
                self.clump_ids.append(cid)
                for j, m in zip(idx, mids):
                    O.bodies[m].state.blockedDOFs = "zXY"
                    self.grain_ids.append(m)
                    self.owner[len(self.grain_ids) - 1] = cid
        self.grains = [O.bodies[i] for i in self.grain_ids]
        self.refresh_radii(stiffness=False)

    GROW_STEPS = 5000
    PREP_DAMPING = 0.2     # local damping during preparation (shear uses --damping)
    SERVO_PERIOD = 5

    def grow(self):
        """PyRunner during preparation: grow all disks by a small factor."""
        if self.grow_left <= 1.0 + 1e-12:
            return
        if max(self.wall_stresses()) > self.p:       # let the walls catch up first
            return
        m = min(self.grow_step, self.grow_left)
        utils.growParticles(m, updateMass=True)
        self.grow_left /= m
        O.engines[1].doSort = True        # make the collider see the new radii now

    def refresh_radii(self, stiffness=True):
        """Update cached radii/areas/masses and reset contact stiffnesses to the final radii."""
        self.radii = np.array([b.shape.radius for b in self.grains])
        self.rmax = float(self.radii.max())
        if self.owner is None:
            self.disk_area = float(np.sum(math.pi * self.radii ** 2))
            self.mass = float(sum(b.state.mass for b in self.grains))
        else:   # union area of each clump (equal disks in a row)
            xy = self.xy()
            area, mass = 0.0, 0.0
            own = self.owner
            order = np.argsort(own, kind="stable")
            _, first, cnt = np.unique(own[order], return_index=True, return_counts=True)
            for f, c in zip(first, cnt):
                j = order[f:f + c]
                r = float(self.radii[j[0]])
                s = float(np.hypot(*(xy[j[1]] - xy[j[0]]))) if c > 1 else 0.0
                area += self.union_area(r, s, int(c))
            self.disk_area = area
            self.mass = float(sum(O.bodies[cid].state.mass for cid in self.clump_ids))
        if stiffness:
            self.reset_stiffness()

    def reset_stiffness(self):
        """kn = 2 E r1 r2/(r1+r2) (wall: E r, its "radius" is the disk's), ks = poisson kn for all contacts, as Ip2 would
        compute them for new contacts (growParticles keeps the stiffness of old contacts)."""
        E, nu = self.a.young, self.a.poisson
        for i in O.interactions:
            if not i.isReal:
                continue
            s1, s2 = O.bodies[i.id1].shape, O.bodies[i.id2].shape
            r1 = getattr(s1, "radius", None)
            r2 = getattr(s2, "radius", None)
            if r1 is not None and r2 is not None:
                kn = 2.0 * E * r1 * r2 / (r1 + r2)
            else:
                kn = E * (r1 if r1 is not None else r2)
            i.phys.kn = kn
            i.phys.ks = nu * kn
            if r1 is not None and r2 is not None and hasattr(i.phys, "kr"):   # CohFrictPhys
                mat = O.bodies[i.id1].material
                i.phys.kr = r1 * r2 * nu * kn * mat.alphaKr
                i.phys.maxRollPl = mat.etaRoll * min(r1, r2)
                i.phys.momentRotationLaw = bool(mat.momentRotationLaw)

    def add_walls(self, x0, x1, y0, y1):
        for name, pos, axis, sense in (("left", x0, 0, 1), ("right", x1, 0, -1),
                                       ("bottom", y0, 1, 1), ("top", y1, 1, -1)):
            w = utils.wall(pos, axis=axis, sense=sense, material=self.mat_w)
            self.walls[name] = O.bodies.append(w)

    def engines(self):
        if self.a.rolling > 0:
            # disk-disk: ScGeom6D + CohFrictPhys (rolling moment); disk-platen: ScGeom + FrictPhys
            loop = InteractionLoop(
                [Ig2_Sphere_Sphere_ScGeom6D(), Ig2_Wall_Sphere_ScGeom()],
                [Ip2_CohFrictMat_CohFrictMat_CohFrictPhys(), Ip2_FrictMat_FrictMat_FrictPhys()],
                [Law2_ScGeom6D_CohFrictPhys_CohesionMoment(useIncrementalForm=True, always_use_moment_law=True),
                 Law2_ScGeom_FrictPhys_CundallStrack()])
        else:
            loop = InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Wall_Sphere_ScGeom()],
                                   [Ip2_FrictMat_FrictMat_FrictPhys()],
                                   [Law2_ScGeom_FrictPhys_CundallStrack()])
        O.engines = [
            ForceResetter(),
            InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Wall_Aabb()]),
            loop,
            PyRunner(command="_reftri_biaxial.servo()", iterPeriod=self.SERVO_PERIOD, label="servoRunner"),
            PyRunner(command="_reftri_biaxial.membrane()", iterPeriod=self.a.membrane_period,
                     dead=True, label="membraneRunner"),
            NewtonIntegrator(damping=self.PREP_DAMPING, label="newton"),
        ]

    # ---------------------------------------------------------- geometry
    def xy(self):
        return np.array([(p[0], p[1]) for p in (b.state.pos for b in self.grains)])

    def wpos(self, name):
        b = O.bodies[self.walls[name]]
        return b.state.pos[0] if name in ("left", "right") else b.state.pos[1]

    def extent(self):
        """(x_left, x_right, y_bot, y_top) of the current boundary."""
        yb, yt = self.wpos("bottom"), self.wpos("top")
        if "left" in self.walls:
            return self.wpos("left"), self.wpos("right"), yb, yt
        xy = self.xy()
        return (float(np.min(xy[:, 0] - self.radii)), float(np.max(xy[:, 0] + self.radii)), yb, yt)

    def chains(self, xy=None):
        """Outermost disks per height bin: (left_idx, right_idx, yb, yt), bottom to top."""
        if xy is None:
            xy = self.xy()
        yb, yt = self.wpos("bottom"), self.wpos("top")
        H = yt - yb
        nb = max(1, int(H / (2.0 * self.rmax * self.a.membrane_bin)))
        k = np.clip(((xy[:, 1] - yb) / H * nb).astype(int), 0, nb - 1)
        out = []
        for key in (xy[:, 0] - self.radii, -(xy[:, 0] + self.radii)):   # left: min x-r; right: max x+r
            order = np.lexsort((key, k))
            _, first = np.unique(k[order], return_index=True)
            out.append(order[first])
        return out[0], out[1], yb, yt

    def polygon(self, xy=None):
        """Specimen outline: right chain up, left chain down, through outer edge points."""
        if xy is None:
            xy = self.xy()
        if "left" in self.walls:
            xl, xr, yb, yt = self.extent()
            return np.array([[xl, yb], [xr, yb], [xr, yt], [xl, yt]])
        L, R, yb, yt = self.chains(xy)
        xr = xy[R, 0] + self.radii[R]
        xl = xy[L, 0] - self.radii[L]
        right = np.vstack([[xr[0], yb], np.c_[xr, xy[R, 1]], [xr[-1], yt]])
        left = np.vstack([[xl[0], yb], np.c_[xl, xy[L, 1]], [xl[-1], yt]])[::-1]
        return np.vstack([right, left])

    @staticmethod
    def shoelace(P):
        x, y = P[:, 0], P[:, 1]
        return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))

    # ---------------------------------------------------------- controllers
    def servo(self):
        """Stress servo of the walls in self.servo_axes, and zero-horizontal-force control of free
        platens during shear (PyRunner every SERVO_PERIOD steps)."""
        if self.shearing and self.a.platens == "free" and self.a.platen_control == "servo":
            for name in ("bottom", "top"):
                wid = self.walls[name]
                fx = O.forces.f(wid)[0]            # net horizontal force (contacts + any tilt force)
                ks, vsum, n = 0.0, 0.0, 0
                for i in O.interactions.withBody(wid):
                    if i.isReal:
                        ks += i.phys.ks
                        vsum += O.bodies[i.id2 if i.id1 == wid else i.id1].state.vel[0]
                        n += 1
                # follow the mean horizontal velocity of the disks touching the platen, plus a
                # correction that drives the net horizontal force to zero
                vmax = 5.0 * self.ref["v_bc"]
                vx = 0.0 if n == 0 else vsum / n + 0.5 * fx / (ks * O.dt * self.SERVO_PERIOD)
                vx = min(vmax, max(-vmax, vx))
                b = O.bodies[wid]
                b.state.vel = Vector3(vx, b.state.vel[1], 0.0)
        if not self.servo_axes:
            return
        yb, yt = self.wpos("bottom"), self.wpos("top")
        H = yt - yb
        W = self.wpos("right") - self.wpos("left") if "left" in self.walls else self.width
        dt = O.dt
        for name in self.servo_axes:
            wid = self.walls[name]
            axis = 0 if name in ("left", "right") else 1
            s = 1.0 if name in ("left", "bottom") else -1.0      # inward direction
            F = -s * O.forces.f(wid)[axis]                        # compressive force on wall
            Ft = self.p * (H if axis == 0 else W) * self.depth
            k = 0.0
            for i in O.interactions.withBody(wid):
                if i.isReal:
                    k += i.phys.kn
            L = W if axis == 0 else H
            vmax = self.vmax_rate * L / 2.0
            # move by the local elastic correction (wall contacts only: an upper bound of the
            # stiffness, so this undershoots) over one servo period; capped at vmax
            v = vmax if k <= 0 else min(vmax, max(-vmax, (Ft - F) / (k * dt * self.SERVO_PERIOD)))
            if self.growing:
                v = min(v, 0.0)          # while disks grow, walls may only retreat
            vel = Vector3(0, 0, 0)
            vel[axis] = s * v
            O.bodies[wid].state.vel = vel

    def membrane(self):
        """Flexible lateral boundary: pressure on the outer polygon of the boundary disks."""
        xy = self.xy()
        L, R, yb, yt = self.chains(xy)
        pt = self.p * self.depth
        new, outline = {}, []
        for side, idx, sgn in ((0, L, -1.0), (1, R, 1.0)):
            xe = xy[idx, 0] + sgn * self.radii[idx]
            pts = np.vstack([[xe[0], yb], np.c_[xe, xy[idx, 1]], [xe[-1], yt]])
            seg = np.diff(pts, axis=0)                                 # (m+1, 2): dx, dy
            fseg = -sgn * pt * np.c_[seg[:, 1], -seg[:, 0]]            # pressure force on each edge
            f = 0.5 * (fseg[:-1] + fseg[1:])
            f[0] += 0.5 * fseg[0]
            f[-1] += 0.5 * fseg[-1]
            self.lat_force[side] = abs(float(np.sum(f[:, 0])))
            for j, fi in zip(idx, f):
                if self.owner is None:
                    new[self.grain_ids[j]] = fi
                else:   # permanent forces on members are not passed to the clump: act on the clump
                    cid = int(self.owner[j])
                    cp = O.bodies[cid].state.pos
                    t = (xy[j, 0] - cp[0]) * fi[1] - (xy[j, 1] - cp[1]) * fi[0]
                    g = new.get(cid, np.zeros(3))
                    new[cid] = g + np.array([fi[0], fi[1], t])
            outline.append(pts if sgn > 0 else pts[::-1])
        self.width = self.shoelace(np.vstack([outline[1], outline[0]])) / (yt - yb)
        if self.shearing and self.a.tilt != 0 and self.a.platens == "free":
            # loading axis tilted by `tilt` degrees: horizontal platen forces = tan(tilt) * axial force
            t = math.tan(math.radians(self.a.tilt))
            for name, sgn in (("top", 1.0), ("bottom", -1.0)):
                wid = self.walls[name]
                fy = abs(O.forces.f(wid)[1])
                new[wid] = np.array([sgn * t * fy, 0.0])
        for bid in self.perm - set(new):
            O.forces.setPermF(bid, Vector3(0, 0, 0))
            if self.owner is not None:
                O.forces.setPermT(bid, Vector3(0, 0, 0))
        for bid, fi in new.items():
            O.forces.setPermF(bid, Vector3(float(fi[0]), float(fi[1]), 0.0))
            if len(fi) > 2:
                O.forces.setPermT(bid, Vector3(0.0, 0.0, float(fi[2])))
        self.perm = set(new)

    def membrane_off(self):
        for bid in self.perm:
            O.forces.setPermF(bid, Vector3(0, 0, 0))
            if self.owner is not None:
                O.forces.setPermT(bid, Vector3(0, 0, 0))
        self.perm = set()

    # ---------------------------------------------------------- measurements
    def wall_stresses(self):
        xl, xr, yb, yt = self.extent()
        H = yt - yb
        fy = 0.5 * (abs(O.forces.f(self.walls["bottom"])[1]) + abs(O.forces.f(self.walls["top"])[1]))
        if "left" in self.walls:
            W = xr - xl
            fx = 0.5 * (abs(O.forces.f(self.walls["left"])[0]) + abs(O.forces.f(self.walls["right"])[0]))
        else:
            W = self.shoelace(self.polygon()) / H
            fx = 0.5 * (self.lat_force[0] + self.lat_force[1])
        return fx / (H * self.depth), fy / (W * self.depth)

    def boundary_state(self):
        """Boundary quantities at the current step (see the module docstring for the keys)."""
        xy = self.xy()
        yb, yt = self.wpos("bottom"), self.wpos("top")
        H = yt - yb
        A = self.shoelace(self.polygon(xy))
        W = A / H
        fy = 0.5 * (abs(O.forces.f(self.walls["bottom"])[1]) + abs(O.forces.f(self.walls["top"])[1]))
        if "left" in self.walls:
            fx = 0.5 * (abs(O.forces.f(self.walls["left"])[0]) + abs(O.forces.f(self.walls["right"])[0]))
        else:
            fx = 0.5 * (self.lat_force[0] + self.lat_force[1])
        s_ax = fy / (W * self.depth)
        s_lat = fx / (H * self.depth)
        ref = self.ref
        H0, A0 = ref.get("H0", H), ref.get("A0", A)
        vbc = ref.get("v_bc", 0.0)
        phi = self.disk_area / A
        return {
            "time": float(O.time),
            "iter": int(O.iter),
            "axial_strain": (H0 - H) / H0,
            "H": H,
            "W": W,
            "v_bc": vbc,
            "D22_bc": -2.0 * vbc / H,
            "t_virtual": vbc * float(O.time) / (0.05 * H0),
            "sigma_axial": s_ax,
            "sigma_lat": s_lat,
            "sigma_ratio": s_ax / s_lat if s_lat > 0 else float("nan"),
            "sin_phi": (s_ax - s_lat) / (s_ax + s_lat) if s_ax + s_lat > 0 else float("nan"),
            "p_mean": 0.5 * (s_ax + s_lat),
            "area": A,
            "vol_strain": A / A0 - 1.0,
            "ln_area_ratio": math.log(A / A0),
            "area_fraction": phi,
            "void_ratio": 1.0 / phi - 1.0,
            "x_top": O.bodies[self.walls["top"]].state.pos[0] - ref.get("x_top0", 0.0),
            "x_bot": O.bodies[self.walls["bottom"]].state.pos[0] - ref.get("x_bot0", 0.0),
            "unbalanced": float(utils.unbalancedForce()),
        }

    # ---------------------------------------------------------- phases
    def converged(self, tol=0.01, unb=0.01):
        sx, sy = self.wall_stresses()
        ok = abs(sx / self.p - 1) < tol and abs(sy / self.p - 1) < tol and utils.unbalancedForce() < unb
        return ok, sx, sy

    def run_until(self, what, chunk, max_steps, tol=0.01, unb=0.01):
        t0, n = _time.time(), 0
        while n < max_steps:
            O.run(chunk, True)
            n += chunk
            ok, sx, sy = self.converged(tol, unb)
            if os.environ.get("REFTRI_DEBUG"):
                xl, xr, yb, yt = self.extent()
                print(f"  {what}: it={O.iter} sxx={sx:.5g} syy={sy:.5g} unb={utils.unbalancedForce():.4f} "
                      f"phi={self.disk_area / ((xr - xl) * (yt - yb)):.4f}", flush=True)
            if ok:
                break
        self.log(f"{what}: {n} steps, {_time.time() - t0:.1f} s, sxx={sx:.4g} syy={sy:.4g} "
                 f"unb={utils.unbalancedForce():.3g} {'converged' if ok else 'NOT converged'}")
        return ok

    def prepare(self):
        a = self.a
        self.materials()
        cache = a.prep_cache
        if cache and os.path.exists(cache):
            z = np.load(cache)
            self.add_grains(z["c"], z["r"], z["owner"] if "owner" in z.files else None)
            self.add_walls(*[float(v) for v in z["box"]])
            loaded = True
            self.log(f"loaded compacted packing from {cache}")
        else:
            if a.grains == "clumps":
                c, r, own, W, H, growth = self.make_clump_cloud()
                self.add_grains(c, r, own)
            else:
                c, r, W, H, growth = self.make_cloud()
                self.add_grains(c, r)
            self.add_walls(0.0, W, 0.0, H)
            loaded = False
        # time step of the full-size disks (PWaveTimeStep = r_min sqrt(rho/E))
        rmin_full = a.d50 / 2.0 * (1.0 - a.fuzz)
        O.dt = a.dt_safety * rmin_full * math.sqrt(a.density / a.young)
        self.engines()
        # wall servo strain-rate cap: 10x the shear strain rate
        self.vmax_rate = 10.0 * a.inertial / (a.d50 * math.sqrt(a.density / a.pressure))
        self.servo_axes = ("left", "right", "bottom", "top")
        if not loaded:
            # grow the disks to full size over GROW_STEPS steps (homogeneous, little agitation)
            self.grow_left = growth
            self.grow_step = growth ** (10.0 / self.GROW_STEPS)
            O.engines = O.engines[:-1] + [PyRunner(command="_reftri_biaxial.grow()", iterPeriod=10,
                                                   label="growRunner")] + O.engines[-1:]
            self.log(f"{len(self.grains)} disks, dt={O.dt:.3g} s, growing x{growth:.3f} and compacting "
                     f"(frictionless) to p={self.p:g} Pa")
            t0 = _time.time()
            self.growing = True
            O.run(self.GROW_STEPS, True)
            while self.grow_left > 1.0 + 1e-12 and O.iter < 20 * self.GROW_STEPS:
                O.run(500, True)
            self.growing = False
            self.log(f"growth: {O.iter} steps, {_time.time() - t0:.1f} s")
            O.engines = [e for e in O.engines if e.label != "growRunner"]
            self.refresh_radii()
        self.run_until("isotropic compaction", 200, 400000, tol=0.03, unb=0.08)
        if cache and not loaded:
            xl, xr, yb, yt = self.extent()
            os.makedirs(os.path.dirname(os.path.abspath(cache)), exist_ok=True)
            extra = {} if self.owner is None else {"owner": self.owner}
            np.savez(cache, c=self.xy(), r=self.radii, box=np.array([xl, xr, yb, yt]), **extra)
        xl, xr, yb, yt = self.extent()
        self.log(f"after compaction: area fraction {self.disk_area / ((xr - xl) * (yt - yb)):.4f}, "
                 f"H/W = {(yt - yb) / (xr - xl):.3f}")

        # raise friction (materials and existing contacts)
        tg = math.tan(math.radians(a.friction))
        tw = math.tan(math.radians(a.platen_friction))
        O.materials[self.mat_g].frictionAngle = math.radians(a.friction)
        O.materials[self.mat_w].frictionAngle = math.radians(min(a.friction, a.platen_friction))
        wall_ids = set(self.walls.values())
        bot = self.walls["bottom"]
        tb = math.tan(math.radians(a.bottom_friction))
        if a.bottom_friction != a.platen_friction:
            mb = O.materials.append(FrictMat(young=a.young, poisson=a.poisson, density=a.density,
                                             frictionAngle=math.radians(min(a.friction, a.bottom_friction)),
                                             label="bottom"))
            O.bodies[bot].material = O.materials[mb]
        for i in O.interactions:
            if i.isReal:
                if bot in (i.id1, i.id2):
                    i.phys.tangensOfFrictionAngle = min(tg, tb)
                elif i.id1 in wall_ids or i.id2 in wall_ids:
                    i.phys.tangensOfFrictionAngle = min(tg, tw)
                else:
                    i.phys.tangensOfFrictionAngle = tg
        if a.rolling > 0:
            O.materials[self.mat_g].momentRotationLaw = True
            self.reset_stiffness()
        if a.imperfection > 0:
            self.add_imperfection(a.imperfection)

        if a.lateral == "membrane":
            for name in ("left", "right"):
                O.bodies.erase(self.walls.pop(name))
            self.servo_axes = ("bottom", "top")
            self.membrane()
            O.engines[[e.label for e in O.engines].index("membraneRunner")].dead = False
        self.run_until("re-equilibration at p with friction", 200, 10000, tol=0.01, unb=0.05)

    def add_imperfection(self, frac):
        """Frictionless disks in a small disc touching the left side."""
        xl, xr, yb, yt = self.extent()
        xy = self.xy()
        rad = frac * (xr - xl)
        c = np.array([xl + rad, yb + self.a.imperfection_y * (yt - yb)])
        sel = np.flatnonzero(np.hypot(*(xy - c).T) < rad)
        if self.owner is not None and len(sel):   # whole clumps
            sel = np.flatnonzero(np.isin(self.owner, np.unique(self.owner[sel])))
        mat = O.materials.append(FrictMat(young=self.a.young, poisson=self.a.poisson, frictionAngle=0.0,
                                          density=self.a.density, label="weak"))
        weak = set()
        for j in sel:
            self.grains[j].material = O.materials[mat]
            weak.add(self.grain_ids[j])
        for i in O.interactions:
            if i.isReal and (i.id1 in weak or i.id2 in weak):
                i.phys.tangensOfFrictionAngle = 0.0
                if hasattr(i.phys, "momentRotationLaw"):
                    i.phys.momentRotationLaw = False
        self.log(f"imperfection: {len(sel)} frictionless disks near ({c[0]:.4g}, {c[1]:.4g})")

    def start_shear(self):
        a = self.a
        O.resetTime()
        O.engines[[e.label for e in O.engines].index("newton")].damping = a.damping
        yb, yt = self.wpos("bottom"), self.wpos("top")
        H0 = yt - yb
        A0 = self.shoelace(self.polygon())
        if a.vbc > 0:
            vbc = a.vbc
        else:
            vbc = a.inertial * H0 / (2.0 * a.d50 * math.sqrt(a.density / a.pressure))
        # choose the step count so that outputs divide it and the final strain is exact
        dt = O.dt
        nsteps = int(math.ceil(a.strain * H0 / (2 * vbc * dt)))
        period = max(1, int(math.ceil(nsteps / a.outputs)))
        nsteps = period * a.outputs
        O.dt = a.strain * H0 / (2 * vbc * nsteps)
        self.nsteps, self.period = nsteps, period
        self.ref = {"H0": H0, "A0": A0, "v_bc": vbc,
                    "x_top0": O.bodies[self.walls["top"]].state.pos[0],
                    "x_bot0": O.bodies[self.walls["bottom"]].state.pos[0]}
        self.servo_axes = ("left", "right") if a.lateral == "walls" else ()
        for name, sgn in (("bottom", 1.0), ("top", -1.0)):
            b = O.bodies[self.walls[name]]
            if a.platens == "free" and a.platen_control == "dynamic":
                b.dynamic = True
                b.state.mass = a.platen_mass * self.mass
                b.state.inertia = Vector3(1, 1, 1) * b.state.mass * H0 ** 2   # rotations blocked anyway
                b.state.blockedDOFs = "yzXYZ"
            b.state.vel = Vector3(0, sgn * vbc, 0)
        self.shearing = True
        self.log(f"shear: H0={H0:.5g} m, W0={A0 / H0:.5g} m, v_bc={vbc:.4g} m/s, "
                 f"rate={2 * vbc / H0:.4g} 1/s, I={2 * vbc / H0 * a.d50 * math.sqrt(a.density / a.pressure):.3g}, "
                 f"{nsteps} steps, dt={O.dt:.4g} s, output every {period} steps")

    # ---------------------------------------------------------- output
    def output(self):
        row = self.boundary_state()
        self.rows.append(row)
        new = not os.path.exists(self.csv) or len(self.rows) == 1
        with open(self.csv, "w" if new else "a") as f:
            if new:
                f.write(",".join(row) + "\n")
            f.write(",".join(repr(v) for v in row.values()) + "\n")
        if self.a.save_positions:
            d = os.path.join(self.out, "positions")
            os.makedirs(d, exist_ok=True)
            xy = self.xy()
            v = np.array([(u[0], u[1]) for u in (b.state.vel for b in self.grains)])
            np.savez(os.path.join(d, f"step_{len(self.rows) - 1:04d}.npz"),
                     ids=np.array(self.grain_ids), x=xy, v=v, radii=self.radii,
                     time=row["time"], iter=row["iter"], axial_strain=row["axial_strain"],
                     polygon=self.polygon(xy))
        if not self.a.quiet:
            print(f"[biaxial] it={row['iter']:7d} eps_a={row['axial_strain']:.4f} "
                  f"s1/s3={row['sigma_ratio']:.3f} eps_v={row['vol_strain']:+.4f} "
                  f"phi={row['area_fraction']:.4f} x_top={row['x_top'] * 1e3:+.3f}mm "
                  f"x_bot={row['x_bot'] * 1e3:+.3f}mm unb={row['unbalanced']:.3f} "
                  f"wall={_time.time() - self.t_shear:.1f}s", flush=True)

    def summary(self, timings):
        r = self.rows
        sr = np.array([x["sigma_ratio"] for x in r])
        ea = np.array([x["axial_strain"] for x in r])
        ev = np.array([x["vol_strain"] for x in r])
        ip, iv = int(np.nanargmax(sr)), int(np.argmin(ev))
        s = {
            "peak_stress_ratio": float(sr[ip]),
            "strain_at_peak": float(ea[ip]),
            "peak_sin_phi": float(r[ip]["sin_phi"]),
            "peak_friction_angle_deg": math.degrees(math.asin(r[ip]["sin_phi"])),
            "final_stress_ratio": float(sr[-1]),
            "min_vol_strain": float(ev[iv]),
            "strain_at_min_vol_strain": float(ea[iv]),
            "final_vol_strain": float(ev[-1]),
            "final_axial_strain": float(ea[-1]),
            "initial_area_fraction": r[0]["area_fraction"],
            "initial_void_ratio": r[0]["void_ratio"],
            "n_disks": len(self.grains),
            "n_clumps": 0 if self.owner is None else len(self.clump_ids),
            "H0": self.ref["H0"], "W0": self.ref["A0"] / self.ref["H0"], "A0": self.ref["A0"],
            "v_bc": self.ref["v_bc"], "dt": O.dt, "shear_steps": self.nsteps,
            "output_period": self.period, "depth": self.depth, "d50": self.d50,
            "inertial_number": 2 * self.ref["v_bc"] / self.ref["H0"] * self.d50
            * math.sqrt(self.a.density / self.a.pressure),
            "stress_ratio_definition": "sigma_axial/sigma_lat (sigma1/sigma3)",
            "vol_strain_definition": "A/A0 - 1, dilation positive",
            "axial_strain_definition": "(H0-H)/H0, compression positive",
            "options": vars(self.a),
            "wall_time_s": timings,
            "cpu_time_s": getattr(self, "cpu_time", None),
            "threads": O.numThreads,
        }
        with open(os.path.join(self.out, "summary.json"), "w") as f:
            json.dump(s, f, indent=1)
        return s


# ------------------------------------------------------------------ module API
SCENE = None


def boundary_state():
    """Boundary quantities of the running scene as a dict (keys: see the module docstring)."""
    return SCENE.boundary_state()


def output_period():
    """Iterations between output steps (use as iterPeriod of a measurement engine)."""
    return SCENE.period


def build(args=None):
    """Build and prepare the scene (compaction, friction, flexible boundary); returns it."""
    global SCENE
    import __main__
    a = args if isinstance(args, argparse.Namespace) else parse_args(args)
    O.reset()
    SCENE = Biaxial(a)
    __main__._reftri_biaxial = SCENE          # PyRunner commands run in __main__'s globals
    __main__.boundary_state = boundary_state
    return SCENE


def reftri_scalars():
    """The boundary row of this output step, under the names reftri's statistics and figures use.

    The scene's own output runner comes first in O.engines and has just measured it; reading its row
    avoids measuring twice. volumetric_strain is compaction positive (geomechanics), i.e. -vol_strain.
    """
    rows = SCENE.rows
    r = rows[-1] if rows and rows[-1]["iter"] == O.iter else SCENE.boundary_state()
    out = dict(r)
    out["stress_ratio"] = r["sigma_ratio"]
    out["volumetric_strain"] = -r["vol_strain"]
    return out


def add_reftri(scene):
    """Add the reftri measurement engine if reftri.yade is importable (and not --no-reftri).

    Output goes into the run folder itself (reftri.pvd, reftri_*.vtu, stats.csv; summary.json is
    shared with the scene). The 'middle' region is the central --middle fraction of the specimen width
    over the full height: by the divergence theorem its mean D22 is then exactly -2 v_bc/H for a
    uniform coverage, whatever localizes inside (a window cut short in height would instead see the
    band's concentrated strain and read up to H/h times the boundary estimate).
    """
    a = scene.a
    if a.no_reftri:
        return False
    try:
        try:
            import reftri.yade  # noqa: F401
        except ImportError:
            plugin = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "plugin")
            sys.path.insert(0, os.path.normpath(plugin))
            import reftri.yade  # noqa: F401
    except ImportError as e:
        scene.log(f"reftri.yade not importable ({e}); running without the measurement engine")
        return False
    import reftri

    H0, W0 = scene.ref["H0"], scene.ref["A0"] / scene.ref["H0"]
    xy = scene.xy()
    xc = 0.5 * (xy[:, 0].min() + xy[:, 0].max())
    yc = 0.5 * (xy[:, 1].min() + xy[:, 1].max())
    middle = reftri.Box([xc - 0.5 * a.middle * W0, yc - H0], [xc + 0.5 * a.middle * W0, yc + H0])
    d_mean = mean_particle_diameter()
    if a.edge_d50 is not None:  # the scene's default edge (in d50, numbers kept) or the deprecated --edge-length
        size = dict(edge_length=a.edge_d50 * a.d50)
        edge_text = (f"{a.edge_d50:g} d50 = {a.edge_d50 * a.d50 / d_mean:.3f} mean particle diameters "
                     f"({a.edge_d50 * a.d50:.4g} m)")
        if a.edge_length > 0:
            scene.log(f"note: --edge-length {a.edge_length:g} is deprecated (it is in disk diameters d50 here, a "
                      f"length in reftri's commands): the same triangles are "
                      f"--edge-diameters {a.edge_d50 * a.d50 / d_mean:.4g} (mean particle diameters)")
    else:
        size = dict(edge_diameters=a.edge_diameters)
        edge_text = (f"{a.edge_diameters:g} mean particle diameters ({a.edge_diameters * d_mean:.4g} m, "
                     f"{a.edge_diameters * d_mean / a.d50:.3f} d50)")
    O.engines += [reftri.yade.engine(iterPeriod=scene.period, **size,
                                     count=a.count, out=scene.out, scalars=reftri_scalars, rate=a.rate,
                                     mode=a.mode, regions={"middle": middle}, seed=a.seed, worker=a.worker, overwrite=a.overwrite,
                                     persistent_count=a.persistent_count,
                                     persistent_vtu_every=a.persistent_vtu_every,
                                     vtu_count=a.vtu_count if a.vtu_count > 0 else None,
                                     min_contacts=a.min_contacts,  # 0: none excluded (coordination still recorded)
                                     rattler_every=5)]  # quasi-static: contacts change slowly
    scene.log(f"reftri measurement engine added: {a.count} triangles of edge {edge_text}, rate {a.rate}, "
              f"mode {a.mode}, middle = central {a.middle:.0%} of the width")
    return True



def mean_particle_diameter() -> float:
    """reftri's unit of triangle size for this scene: 2 x the mean radius of the grains the engine sees (spheres
    that are not clump members, and clumps as the sphere of their members' volume), as `reftri.yade` reads them."""
    radii = []
    for b in O.bodies:
        if b is None or b.isClumpMember:
            continue
        if b.isClump:
            vol = sum(O.bodies[i].shape.radius ** 3 for i in b.shape.members.keys())
            radii.append(vol ** (1.0 / 3.0))
        elif type(b.shape).__name__ == "Sphere":
            radii.append(b.shape.radius)
    return 2.0 * float(np.mean(radii))


def refuse_an_earlier_run(a) -> None:
    """Before the preparation (minutes): a run folder holding an earlier reftri run is refused (the engine would
    refuse it at the end of the preparation), unless --overwrite."""
    if a.no_reftri or a.overwrite:
        return
    try:
        try:
            from reftri.io.sinks import earlier_run_files
        except ImportError:
            sys.path.insert(0, os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "plugin")))
            from reftri.io.sinks import earlier_run_files
    except ImportError:
        return  # no reftri (add_reftri says so), or one without the check
    old = earlier_run_files(a.out) + earlier_run_files(os.path.join(a.out, "persistent"))
    if old:
        print(f"biaxial.py: {a.out} holds an earlier run ({len(old)} files, e.g. {old[0].name}); "
              "choose another --out, or --overwrite", file=sys.stderr)
        raise SystemExit(2)


def main(argv=None):
    t0 = _time.time()
    s = build(argv)
    refuse_an_earlier_run(s.a)
    os.makedirs(s.out, exist_ok=True)
    s.csv = os.path.join(s.out, "boundary.csv")
    if os.path.exists(s.csv):
        os.remove(s.csv)
    s.prepare()
    t1 = _time.time()
    s.start_shear()
    # first engine: sees positions after exactly O.iter steps, so H = H0 - 2 v_bc O.time
    O.engines = [PyRunner(command="_reftri_biaxial.output()", iterPeriod=s.period, initRun=True,
                          label="outputRunner")] + O.engines
    with_reftri = add_reftri(s)
    s.t_shear = _time.time()
    c1 = _time.process_time()
    O.run(s.nsteps + 1, True)          # outputs at iter 0, period, ..., nsteps
    t2 = _time.time()
    # CPU time of YADE's own process over the shear (all its threads, the engine's included; not the
    # worker's): less sensitive than wall time to what else the host runs (benchmarks/yade_overhead.py)
    s.cpu_time = {"shear": _time.process_time() - c1}
    summ = s.summary({"prepare": t1 - t0, "shear": t2 - t1, "total": t2 - t0})
    s.log(f"done: peak sigma1/sigma3 = {summ['peak_stress_ratio']:.3f} at axial strain "
          f"{summ['strain_at_peak']:.4f}; min vol_strain {summ['min_vol_strain']:+.4f} at "
          f"{summ['strain_at_min_vol_strain']:.4f}; final vol_strain {summ['final_vol_strain']:+.4f}; "
          f"wall time {t2 - t0:.1f} s (prepare {t1 - t0:.1f}, shear {t2 - t1:.1f})")
    if with_reftri:
        import reftri.yade

        t3 = _time.time()
        final = reftri.yade.close(summary={"scene": summ})  # one summary.json: the scene's and the engine's
        s.log(f"reftri: {final['n_steps']} output steps in {s.out} (reftri.pvd, stats.csv); engine "
              f"{final['engine_seconds']:.2f} s in YADE's thread = {100 * final['engine_seconds'] / (t2 - t1):.2f}% "
              f"of the shear wall time; worker finished {_time.time() - t3:.1f} s after the run")
        cpu = [final.get("worker_cpu_seconds")] + [o.get("worker_cpu_seconds") for o in final.get("also", [])]
        if all(c is not None for c in cpu):
            s.log(f"reftri: worker processes used {sum(cpu):.1f} s of CPU ({100 * sum(cpu) / (t2 - t1):.1f}% of one "
                  "core over the shear; it slows YADE too, see benchmarks/yade_overhead.py)")
    return s


if __name__ == "__main__":
    main()
