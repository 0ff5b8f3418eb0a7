"""YADE's own per-particle strain: ``TesselationWrapper.computeDeformations`` (real YADE, in a subprocess).

YADE runs as ``<python> /usr/bin/yade -n -x script.py``; the two states go in
and the tensors come back through .npz files in a temporary directory. Nothing
that loads vtk is imported inside YADE, and this module imports nothing of YADE.

Facts this adapter relies on (YADE 2023.02a, checked here):

* the triangulation is 3D: a flat 2D set (all z = 0) gives 0 cells. 2D frames
  are therefore lifted to 3D with a random z offset per particle, uniform over
  half a diameter (the same offset in both states, so u_z = 0), and no walls.
* ``deformation(id, i, j)`` (i, j 1-based) is the displacement gradient between
  state 0 and state 1, evaluated on the FINAL configuration (for x1 = (I + A) x0
  it returns A (I + A)^-1): first order in the increment, where the central
  difference of the other methods is second order. L = grad u / dt.
* particles it cannot compute (cells on the hull of the slab, about 4 % at N = 3000)
  come back as an exact all-zero tensor: those are flagged invalid here. A true
  zero gradient computes to rounding noise (about 1e-12), not to exact zeros.
* with two frames a particle whose gradient inverts the local map (det(I - grad u) <= 0)
  is flagged, as the central-difference estimators flag det F <= 0.
* body ids must be 0..N-1 (``defToVtk`` assumes it; we renumber), and
  ``calcVolPoroDef`` segfaults, so it is never called.

From one frame with velocities, the two states are x -/+ v h/2 with a small h
(``increment`` times d50 over the velocity spread), so the result is L to
first order in h. Evaluates at particle centres only; slow (process start-up
about 2 s, then roughly 0.1 ms per particle): the bench runs it at small N only.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Any, Dict, Tuple

import numpy as np

from ._common import Estimator, MotionData

YADE_SCRIPT = r'''
import sys, time
import numpy as np
t_start = time.time()
inp, out = sys.argv[-2], sys.argv[-1]
d = np.load(inp)
x0, x1, r = d["x0"], d["x1"], d["radii"]
n = len(r)
from yade import utils
O.bodies.append([utils.sphere((float(p[0]), float(p[1]), float(p[2])), float(rr)) for p, rr in zip(x0, r)])
tw = TesselationWrapper()
tw.setState(0)
for k in range(n):
    O.bodies[k].state.pos = Vector3(float(x1[k, 0]), float(x1[k, 1]), float(x1[k, 2]))
tw.setState(1)
t0 = time.time()
tw.computeDeformations()
t1 = time.time()
G = np.empty((n, 3, 3))
for k in range(n):
    for a in range(3):
        for b in range(3):
            G[k, a, b] = tw.deformation(k, a + 1, b + 1)
np.savez(out, G=G, compute_s=t1 - t0, total_s=time.time() - t_start)
try:  # YADE leaves its session directory /tmp/yade-XXXXXX behind (it ignores TMPDIR): remove ours
    import os, shutil
    shutil.rmtree(os.path.dirname(O.tmpFilename()), ignore_errors=True)
except Exception:
    pass
'''


def yade_command() -> str:
    return os.environ.get("REFTRI_YADE", "/usr/bin/yade")


class YadeTesselation(Estimator):
    """Per-particle deformation from YADE's TesselationWrapper (see the module docstring)."""

    name = "yade_tw"
    supports_points = False
    central_difference = False  # final-configuration gradient; inversion checked on det(I - grad u) below

    @classmethod
    def defaults(cls) -> Dict[str, Any]:
        return dict(z_offset=0.5, increment=1e-6, timeout=600.0, seed=0)

    @classmethod
    def available(cls) -> Tuple[bool, str]:
        exe = yade_command()
        if not (os.path.exists(exe) or shutil.which(exe)):
            return False, f"YADE not found at {exe} (set REFTRI_YADE)"
        return True, ""

    def _compute(self, data: MotionData, q: np.ndarray, at_particles: bool):
        p = self.params
        d = data.dim
        n = data.n
        if data.x0 is not None:
            x0, x1, dt = data.x0, data.x1, float(data.dt)
        else:
            spread = float(np.sqrt(((data.v - data.v.mean(axis=0)) ** 2).sum(axis=1).mean())) or 1.0
            dt = float(p["increment"]) * data.d50 / spread * data.n ** (1.0 / d)
            x0 = data.x - 0.5 * dt * data.v
            x1 = data.x + 0.5 * dt * data.v
        if d == 2:
            rng = np.random.default_rng(p["seed"])
            z = rng.uniform(-0.5, 0.5, n) * float(p["z_offset"]) * 2.0 * data.radii
            x0 = np.column_stack([x0, z])
            x1 = np.column_stack([x1, z])
        info: Dict[str, Any] = {}
        with tempfile.TemporaryDirectory(prefix="reftri_yade_") as tmp:
            script = os.path.join(tmp, "tw.py")
            inp = os.path.join(tmp, "in.npz")
            out = os.path.join(tmp, "out.npz")
            with open(script, "w") as f:
                f.write(YADE_SCRIPT)
            np.savez(inp, x0=x0, x1=x1, radii=data.radii)
            cmd = [sys.executable, yade_command(), "-n", "-x", script, inp, out]
            t = time.perf_counter()
            env = dict(os.environ, OMP_NUM_THREADS="1", TMPDIR=tmp)  # YADE's own /tmp/yade-XXXX goes with tmp
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=float(p["timeout"]), cwd=tmp, env=env)
            info["subprocess_s"] = time.perf_counter() - t
            if proc.returncode != 0 or not os.path.exists(out):
                tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-3:]
                raise RuntimeError(f"yade exited with code {proc.returncode}: {' | '.join(tail)[:300]}")
            res = np.load(out)
            G = res["G"]
            info["yade_compute_s"] = float(res["compute_s"])
            info["yade_total_s"] = float(res["total_s"])
        zero = ~np.any(G != 0.0, axis=(1, 2))
        info["n_zero_tensors"] = int(zero.sum())
        L = G[:, :d, :d] / dt
        valid = ~zero & np.isfinite(L).all(axis=(1, 2))
        if data.x0 is not None:  # x0 = x1 - u: dx0/dx1 = I - grad u must keep its orientation
            inv = valid & (np.linalg.det(np.eye(3) - np.where(np.isfinite(G), G, 0.0)) <= 0.0)
            info["n_inverted"] = int(inv.sum())
            valid &= ~inv
        return L, valid, valid.astype(np.int64), info
