"""Triaxial compression of a cuboid of spheres between six rigid walls (YADE), as YADE users build it.

The 3D scene of the reference-tetrahedron method: a dense polydisperse packing of spheres in a box of
six frictionless walls (`utils.aabbWalls`) driven by YADE's `TriaxialStressController`, the way YADE's own
triaxial examples (examples/triax-tutorial) do it, with the measurement engine (`reftri.yade.engine`)
added with one line when ``import reftri.yade`` works and ``--no-reftri`` is not given.

Run (from the repository root)::

    python /usr/bin/yade -n -j1 -x yade_scripts/triaxial3d.py                    # 2000 spheres to 15 %
    python /usr/bin/yade -n -j1 -x yade_scripts/triaxial3d.py --n 1000 --strain 0.05   # quick
    python /usr/bin/yade -n -j1 -x yade_scripts/triaxial3d.py --plane-strain     # z walls held still

Every option can also be given as ``REFTRI_<NAME>`` in the environment; the command line wins.

What the scene does
-------------------
* Particles: N spheres (``--n``, default 2000), diameters uniform in d50 (1 +- ``--fuzz``), d50 = 2 mm,
  density 2650 kg/m^3, linear elastic-frictional contacts (FrictMat, Cundall-Strack), E = 2e8 Pa (contact
  stiffness level kn/(p d) ~ E/p = 2000 at p = 100 kPa), ks/kn = 0.5. Box: aspect ``--aspect``
  (height/width, 2 by default), sized so that the packing is about 10 d50 wide for 2000 spheres.
* Preparation: a random cloud (`pack.SpherePack.makeCloud`, porosity about 0.6) is compacted
  isotropically to p (``--pressure``, 100 kPa) by growing the radii (``internalCompaction``, local damping 0.5) with
  friction ``--compaction-friction`` (0 deg by default: the densest packing, porosity about 0.36), until
  the unbalanced force ratio < 0.01 and the mean stress is within 1 % of p; then the friction of the
  spheres and their contacts is raised to ``--friction`` (30 deg). ``--prep-cache FILE`` saves the
  compacted state (`O.save`) and loads it when it exists (the overhead benchmark's runs all start from it).
* Loading: the lateral walls (x, and z unless ``--plane-strain``) hold the stress p (stressMask); the
  top and bottom walls (y) move at the axial strain rate ``--rate`` (1/s; default from the inertial number
  ``--inertial`` 1e-3: rate = I / (d50 sqrt(rho/p))), until the axial strain ``--strain`` (0.15). Local
  damping ``--damping`` (0.2). Time and iteration are reset to 0 when loading starts.
* Output every ``--period`` iterations (200): a row of boundary.csv (the scene's boundary quantities
  below) and, with the engine, an output step of tetrahedra (``--count`` per step for the statistics,
  ``--vtu-count`` of them in each VTU) with the 'middle' region: the central ``--middle`` fraction of
  the width and depth over the full height (by the divergence theorem its mean D22 equals the wall-gap
  rate for a uniform coverage, whatever localizes inside, as in the 2D scene).

boundary.csv / the statistics rows: time, iter; axial_strain = (H0 - H)/H0 (compression positive); H, W,
D [m]: the wall gaps along y (axial), x, z; D11_bc, D22_bc, D33_bc [1/s]: the rates of the wall gaps,
(v_max - v_min)/gap along each axis (from the walls' velocities); v_bc = the axial walls' speed (each);
sigma_axial, sigma_lat [Pa]: the stresses on the y walls and the mean of the lateral walls' (compression
positive); stress_ratio = sigma_axial/sigma_lat; p_mean, q; vol_strain = V/V0 - 1 of the box (dilation
positive); porosity; unbalanced.

What was measured (this machine, YADE 2023.02a at -j1): see the README's "The scenes" and
benchmarks/yade_overhead.py. The shear pattern: with rigid, frictionless walls on all six sides the
specimen deforms homogeneously (barrelling is impossible) up to about 15 %: the mean D of the middle
region follows the wall-gap rates to within the wall layers' offset (`reftri validate`; README, "3D runs": at the
default size the material between the outer centres deforms at 1.07 of the lateral wall rate and 1.05 of the
platens', since the spheres touching the walls move with them and the first layer gap deforms faster; the
offset falls as d/W: an axis is judged against the exact tiling while that is more than 3 % off the walls, below about
25 d between them); ``--plane-strain`` is the setting in which a single shear plane may
form (no validated dominant plane yet: see the README).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time as _time

import numpy as np

from yade import O, pack, utils
from yade.wrapper import (Bo1_Box_Aabb, Bo1_Sphere_Aabb, ForceResetter, FrictMat, GlobalStiffnessTimeStepper,
                          Ig2_Box_Sphere_ScGeom, Ig2_Sphere_Sphere_ScGeom, InsertionSortCollider, InteractionLoop,
                          Ip2_FrictMat_FrictMat_FrictPhys, Law2_ScGeom_FrictPhys_CundallStrack, NewtonIntegrator,
                          PyRunner, TriaxialStressController)
from yade.minieigenHP import Vector3

OPTIONS = [
    ("n", int, 2000, "number of spheres"),
    ("strain", float, 0.15, "axial strain (compression positive) at which loading stops"),
    ("period", int, 200, "iterations between output steps"),
    ("out", str, "runs/yade_triaxial3d", "run folder (boundary.csv, summary.json, reftri output)"),
    ("d50", float, 2e-3, "mean sphere diameter [m]"),
    ("fuzz", float, 0.3, "relative half-width of the uniform diameter distribution"),
    ("aspect", float, 2.0, "height/width of the specimen"),
    ("pressure", float, 1e5, "confining stress p [Pa]"),
    ("young", float, 2e8, "contact modulus E [Pa]"),
    ("poisson", float, 0.5, "ks/kn"),
    ("density", float, 2650.0, "sphere density [kg/m^3]"),
    ("friction", float, 30.0, "interparticle friction angle during loading [deg]"),
    ("compaction_friction", float, 0.0, "interparticle friction angle during compaction [deg] (0: densest)"),
    ("damping", float, 0.2, "NewtonIntegrator local damping"),
    ("inertial", float, 1e-3, "inertial number I = rate d50 sqrt(rho/p); sets the axial strain rate"),
    ("rate", float, 0.0, "axial strain rate [1/s]; > 0 overrides --inertial"),
    ("plane_strain", "flag", False, "hold the z walls still (plane strain) instead of at the stress p"),
    ("seed", int, 1, "random seed of the packing"),
    ("prep_cache", str, "", "file (.yade.gz): load the compacted state if it exists, else save it there"),
    ("no_reftri", "flag", False, "do not add the reftri measurement engine"),
    ("edge_diameters", float, -1.0, "reftri: tetrahedron edge length in mean particle diameters (reftri's one unit "
     "of triangle size: 2 x the mean radius of the spheres at the first output step, after compaction); <0: the "
     "scene's default, an edge of 5 d50 (the nominal diameter above; 4.5 mean particle diameters of the "
     "default compacted packing, the log gives the figure)"),
    ("count", int, 3000, "reftri: tetrahedra per output step for the statistics"),
    ("vtu_count", int, 0, "reftri: of which this many are written to each VTU; 0: all"),
    ("persistent_count", int, 0, "reftri: also follow this many persistent tetrahedra (OUT/persistent/)"),
    ("persistent_edge_diameters", float, -1.0, "reftri: edge of the persistent tetrahedra in mean particle "
     "diameters; <0: the statistics' edge (eq. 14 on a material box: README, 'Eq. 14 in 3D')"),
    ("area_cell", float, -1.0, "reftri: side of the area means' cells in edge lengths; <0: the Tracker's default "
     "(area_cell, 1 edge)"),
    ("block_cell", float, -1.0, "reftri: side of the particle blocks of the *_block_* errors in edge lengths; <0: the "
     "Tracker's default (block_cell: the area cell)"),
    ("area_mean", str, "", "reftri: the area means, cells or regression (empty: the Tracker's default, area_mean "
     "'auto': regression in 3D)"),
    ("rate_mode", str, "increment", "reftri: L from position increments (increment) or velocities (velocity)"),
    ("middle", float, 0.5, "reftri: width and depth fraction of the 'middle' region (central, full height)"),
    ("worker", str, "process", "reftri: tracker in a worker process (process) or in YADE's thread (inline)"),
    ("overwrite", "flag", False, "reftri: a run folder that holds an earlier run is refused unless --overwrite, "
     "which removes that run's files first"),
    ("quiet", "flag", False, "less printing"),
]


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="triaxial3d.py", description=__doc__.split("\n")[0])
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
    if a.rate_mode not in ("increment", "velocity"):
        ap.error("--rate-mode must be increment or velocity")
    if a.n < 50 or a.period < 1 or not 0 < a.strain < 0.5:
        ap.error("need --n >= 50, --period >= 1 and 0 < --strain < 0.5")
    return a


class Triaxial:
    """The scene: construction, compaction, loading and the boundary measurements."""

    def __init__(self, a):
        self.a = a
        self.rows = []
        self.out = a.out
        os.makedirs(self.out, exist_ok=True)
        self.csv = os.path.join(self.out, "boundary.csv")

    def log(self, *msg):
        if not self.a.quiet:
            print("[triaxial3d]", *msg, flush=True)

    # ---------------------------------------------------------- construction
    def build(self):
        a = self.a
        O.reset()
        O.materials.append(FrictMat(young=a.young, poisson=a.poisson, frictionAngle=math.radians(a.compaction_friction),
                                    density=a.density, label="spheres"))
        O.materials.append(FrictMat(young=a.young, poisson=a.poisson, frictionAngle=0.0, density=0.0, label="walls"))
        # a box that the spheres fill at porosity ~0.55 before growing
        vol = a.n * math.pi / 6.0 * a.d50 ** 3 * (1 + a.fuzz ** 2) / 0.45
        w = (vol / a.aspect) ** (1.0 / 3.0)
        mn, mx = Vector3(0, 0, 0), Vector3(w, a.aspect * w, w)
        walls = utils.aabbWalls([mn, mx], thickness=0, material="walls")
        self.wall_ids = O.bodies.append(walls)
        sp = pack.SpherePack()
        sp.makeCloud(mn, mx, 0.5 * a.d50 * 0.85, a.fuzz, a.n, False, 0.95, seed=a.seed)
        if len(sp) < a.n:
            raise RuntimeError(f"makeCloud placed {len(sp)} of {a.n} spheres")
        O.bodies.append([utils.sphere(c, r, material="spheres") for c, r in sp])
        self.triax = TriaxialStressController(maxMultiplier=1.0 + 2e4 / a.young, finalMaxMultiplier=1.0 + 2e3 / a.young,
                                              thickness=0, stressMask=7, internalCompaction=True, label="triax")
        self.engines()
        self.triax.goal1 = self.triax.goal2 = self.triax.goal3 = -a.pressure

    def engines(self):
        O.engines = [
            ForceResetter(),
            InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Box_Aabb()]),
            InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Box_Sphere_ScGeom()], [Ip2_FrictMat_FrictMat_FrictPhys()],
                            [Law2_ScGeom_FrictPhys_CundallStrack()]),
            GlobalStiffnessTimeStepper(active=1, timeStepUpdateInterval=100, timestepSafetyCoefficient=0.8),
            self.triax,
            NewtonIntegrator(damping=0.5, label="newton"),  # compaction; --damping while loading
        ]

    def compact(self):
        t0 = _time.time()
        while True:
            O.run(1000, True)
            unb = utils.unbalancedForce()
            dev = abs(self.triax.meanStress + self.a.pressure) / self.a.pressure
            if unb < 0.01 and dev < 0.01:
                break
            if O.iter > 400000:
                raise RuntimeError(f"compaction did not converge (unbalanced {unb:.3g}, stress off by {dev:.2%})")
        self.log(f"compacted: porosity {self.triax.porosity:.4f}, mean stress {-self.triax.meanStress:.4g} Pa, "
                 f"{O.iter} iterations, {_time.time() - t0:.1f} s")
        # friction for the loading, on the material and on the contacts that exist
        utils.setContactFriction(math.radians(self.a.friction))

    def prepare(self):
        cache = self.a.prep_cache
        if cache and os.path.exists(cache):
            O.load(cache)
            self.triax = [e for e in O.engines if isinstance(e, TriaxialStressController)][0]
            self.wall_ids = [self.triax.wall_left_id, self.triax.wall_right_id, self.triax.wall_bottom_id,
                             self.triax.wall_top_id, self.triax.wall_back_id, self.triax.wall_front_id]
            self.log(f"loaded the compacted state from {cache}")
        else:
            self.build()
            self.compact()
            if cache:
                O.save(cache)
                self.log(f"saved the compacted state to {cache}")
        O.run(1, True)  # a saved state holds no forces or wall stresses: one step computes them (in both paths)

    # ---------------------------------------------------------- measurements
    def wall(self, name):
        return O.bodies[getattr(self.triax, f"wall_{name}_id")].state

    def boundary_state(self):
        t = self.triax
        pairs = {"x": ("left", "right", 0), "y": ("bottom", "top", 1), "z": ("back", "front", 2)}
        gap, rate = {}, {}
        for axis, (lo, hi, k) in pairs.items():
            a, b = self.wall(lo), self.wall(hi)
            gap[axis] = b.pos[k] - a.pos[k]
            rate[axis] = (b.vel[k] - a.vel[k]) / gap[axis]
        # TriaxialStressController.stress(id): the stress on a wall, compression negative on both walls of a pair
        s_ax = -0.5 * (t.stress(t.wall_bottom_id)[1] + t.stress(t.wall_top_id)[1])
        s_x = -0.5 * (t.stress(t.wall_left_id)[0] + t.stress(t.wall_right_id)[0])
        s_z = -0.5 * (t.stress(t.wall_back_id)[2] + t.stress(t.wall_front_id)[2])
        s_lat = 0.5 * (s_x + s_z)
        ref = self.ref
        V = gap["x"] * gap["y"] * gap["z"]
        return {
            "time": float(O.time), "iter": int(O.iter),
            "axial_strain": (ref["H0"] - gap["y"]) / ref["H0"],
            "H": gap["y"], "W": gap["x"], "D": gap["z"],
            "D11_bc": rate["x"], "D22_bc": rate["y"], "D33_bc": rate["z"],
            "v_bc": 0.5 * (self.wall("bottom").vel[1] - self.wall("top").vel[1]),
            "sigma_axial": s_ax, "sigma_lat": s_lat, "sigma_x": s_x, "sigma_z": s_z,
            "stress_ratio": s_ax / s_lat if s_lat > 0 else float("nan"),
            "p_mean": (s_ax + s_x + s_z) / 3.0, "q": s_ax - s_lat,
            "vol_strain": V / ref["V0"] - 1.0, "ln_volume_ratio": math.log(V / ref["V0"]),
            "porosity": float(t.porosity), "unbalanced": float(utils.unbalancedForce()),
        }

    def output(self):
        row = self.boundary_state()
        self.rows.append(row)
        with open(self.csv, "w" if len(self.rows) == 1 else "a") as f:
            if len(self.rows) == 1:
                f.write(",".join(row) + "\n")
            f.write(",".join(repr(v) for v in row.values()) + "\n")
        if not self.a.quiet and (len(self.rows) - 1) % 10 == 0:
            print(f"[triaxial3d] it={row['iter']:7d} eps_a={row['axial_strain']:.4f} q/p={row['q'] / max(row['p_mean'], 1e-300):.3f} "
                  f"eps_v={row['vol_strain']:+.4f} unb={row['unbalanced']:.3f} wall={_time.time() - self.t_load:.1f}s",
                  flush=True)

    # ---------------------------------------------------------- loading
    def start_loading(self):
        a = self.a
        t = self.triax
        O.resetTime()
        t.internalCompaction = False
        rate = a.rate if a.rate > 0 else a.inertial / (a.d50 * math.sqrt(a.density / a.pressure))
        if a.plane_strain:
            t.stressMask = 1
            t.goal1, t.goal2, t.goal3 = -a.pressure, -rate, 0.0
        else:
            t.stressMask = 5
            t.goal1, t.goal2, t.goal3 = -a.pressure, -rate, -a.pressure
        O.engines[[e.label for e in O.engines].index("newton")].damping = a.damping
        H0 = self.wall("top").pos[1] - self.wall("bottom").pos[1]
        W0 = self.wall("right").pos[0] - self.wall("left").pos[0]
        D0 = self.wall("front").pos[2] - self.wall("back").pos[2]
        self.ref = {"H0": H0, "W0": W0, "D0": D0, "V0": H0 * W0 * D0, "rate": rate}
        # iterations: the time step is GlobalStiffnessTimeStepper's (it changes little while loading)
        self.nsteps = int(math.ceil(math.log(1.0 / (1.0 - a.strain)) / rate / O.dt / a.period)) * a.period
        self.log(f"loading: H0={H0:.4g} m, W0={W0:.4g} m, D0={D0:.4g} m, rate {rate:.4g} 1/s, dt {O.dt:.3g} s, "
                 f"about {self.nsteps} iterations, output every {a.period}"
                 + (", plane strain (z walls still)" if a.plane_strain else ""))

    def loaded_enough(self):
        return (self.ref["H0"] - (self.wall("top").pos[1] - self.wall("bottom").pos[1])) / self.ref["H0"] >= self.a.strain

    def summary(self, timings, cpu):
        r = self.rows
        q_over_p = np.array([x["q"] / x["p_mean"] for x in r])
        ip = int(np.nanargmax(q_over_p))
        s = {
            "n_spheres": len([b for b in O.bodies if b.shape.__class__.__name__ == "Sphere"]),
            "peak_q_over_p": float(q_over_p[ip]), "strain_at_peak": r[ip]["axial_strain"],
            "final_axial_strain": r[-1]["axial_strain"], "final_vol_strain": r[-1]["vol_strain"],
            "initial_porosity": r[0]["porosity"], "loading_iterations": int(O.iter), "output_period": self.a.period,
            "H0": self.ref["H0"], "W0": self.ref["W0"], "D0": self.ref["D0"], "axial_strain_rate": self.ref["rate"],
            "d50": self.a.d50, "plane_strain": self.a.plane_strain, "options": vars(self.a),
            "wall_time_s": timings, "cpu_time_s": cpu, "threads": O.numThreads,
        }
        with open(os.path.join(self.out, "summary.json"), "w") as f:
            json.dump(s, f, indent=1)
        return s


SCENE = None


def reftri_scalars():
    """The boundary row of this output step (the scene's output runner, first in O.engines, measured it)."""
    rows = SCENE.rows
    return dict(rows[-1] if rows and rows[-1]["iter"] == O.iter else SCENE.boundary_state())


def add_reftri(scene):
    a = scene.a
    if a.no_reftri:
        return False
    try:
        try:
            import reftri.yade  # noqa: F401
        except ImportError:
            sys.path.insert(0, os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "plugin")))
            import reftri.yade  # noqa: F401
    except ImportError as e:
        scene.log(f"reftri.yade not importable ({e}); running without the measurement engine")
        return False
    import reftri

    lo = [scene.wall("left").pos[0], scene.wall("bottom").pos[1], scene.wall("back").pos[2]]
    hi = [scene.wall("right").pos[0], scene.wall("top").pos[1], scene.wall("front").pos[2]]
    c = [0.5 * (u + v) for u, v in zip(lo, hi)]
    half = [0.5 * a.middle * (hi[0] - lo[0]), 2.0 * (hi[1] - lo[1]), 0.5 * a.middle * (hi[2] - lo[2])]
    middle = reftri.Box([c[k] - half[k] for k in range(3)], [c[k] + half[k] for k in range(3)])
    d_mean = 2.0 * float(np.mean([b.shape.radius for b in O.bodies
                                  if b is not None and not b.isClumpMember and type(b.shape).__name__ == "Sphere"]))
    if a.edge_diameters > 0:
        size = dict(edge_diameters=a.edge_diameters)
        edge_text = f"{a.edge_diameters:g} mean particle diameters ({a.edge_diameters * d_mean:.4g} m)"
    else:  # the scene's default edge, 5 nominal d50 (numbers kept)
        size = dict(edge_length=5.0 * a.d50)
        edge_text = f"5 d50 = {5.0 * a.d50 / d_mean:.3f} mean particle diameters ({5.0 * a.d50:.4g} m)"
    O.engines += [reftri.yade.engine(iterPeriod=a.period, **size, count=a.count,
                                     out=scene.out, scalars=reftri_scalars, rate=a.rate_mode,
                                     regions={"middle": middle}, seed=a.seed, worker=a.worker, overwrite=a.overwrite,
                                     quantities=("D11", "D22", "D33", "D12", "tr_L", "gdot_max"),
                                     persistent_count=a.persistent_count,
                                     persistent_edge_diameters=(a.persistent_edge_diameters
                                                                if a.persistent_edge_diameters > 0 else None),
                                     vtu_count=a.vtu_count if a.vtu_count > 0 else None, rattler_every=5,
                                     **({"area_cell": a.area_cell} if a.area_cell > 0 else {}),
                                     **({"block_cell": a.block_cell} if a.block_cell > 0 else {}),
                                     **({"area_mean": a.area_mean} if a.area_mean else {}))]
    scene.log(f"reftri engine added: {a.count} tetrahedra of edge {edge_text} per output step, "
              f"rate {a.rate_mode}, middle = central {a.middle:.0%} of width and depth")
    return True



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
        print(f"triaxial3d.py: {a.out} holds an earlier run ({len(old)} files, e.g. {old[0].name}); "
              "choose another --out, or --overwrite", file=sys.stderr)
        raise SystemExit(2)


def main(argv=None):
    global SCENE
    import __main__

    t0 = _time.time()
    a = parse_args(argv)
    refuse_an_earlier_run(a)
    s = SCENE = Triaxial(a)
    __main__._reftri_triaxial = s  # PyRunner commands run in __main__'s globals
    if os.path.exists(s.csv):
        os.remove(s.csv)
    s.prepare()
    t1 = _time.time()
    s.start_loading()
    s.t_load = _time.time()
    # first engine: sees the positions after exactly O.iter steps and the forces of the last one
    O.engines = [PyRunner(command="_reftri_triaxial.output()", iterPeriod=a.period, initRun=True,
                          label="outputRunner")] + O.engines
    with_reftri = add_reftri(s)
    c1 = _time.process_time()
    while not s.loaded_enough():
        O.run(a.period * 10, True)  # outputs at 0, period, ...; stops on a multiple of 10 periods
    O.run(1, True)  # the last output step
    t2, cpu = _time.time(), {"loading": _time.process_time() - c1}
    summ = s.summary({"prepare": t1 - t0, "loading": t2 - t1, "total": t2 - t0}, cpu)
    s.log(f"done: peak q/p {summ['peak_q_over_p']:.3f} at axial strain {summ['strain_at_peak']:.4f}; final "
          f"vol_strain {summ['final_vol_strain']:+.4f}; {O.iter} iterations; wall time {t2 - t0:.1f} s "
          f"(prepare {t1 - t0:.1f}, loading {t2 - t1:.1f})")
    if with_reftri:
        import reftri.yade

        final = reftri.yade.close(summary={"scene": summ})
        s.log(f"reftri: {final['n_steps']} output steps in {s.out}; engine {final['engine_cpu_seconds']:.2f} s CPU in "
              f"YADE's thread, worker {final.get('worker_cpu_seconds', 0.0):.1f} s CPU")
    return s


if __name__ == "__main__":
    main()
