"""A small synthetic biaxial-like run folder to try `reftri inspect` on (`make_demo_run`, `reftri inspect --demo`).

The particles move with a known field: homogeneous compression by two platens plus a shear band at a given angle
that nucleates from parallel bands in both conjugate directions (method.md eqs. 12-13), written by the same
`reftri.Tracker` as every simulator adapter.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Dict

import numpy as np

from reftri.core.boundary import platen_rate


def _demo_field(x: np.ndarray, t: float, p: Dict[str, float], rng: np.random.Generator, rattler: np.ndarray,
                noise: bool = True) -> np.ndarray:
    """Velocities of the demo: homogeneous compression + a 55 deg band nucleating from parallel bands."""
    d = x.shape[1]
    tau = t / p["T"]
    H = p["H0"] - 2.0 * p["v_bc"] * t
    centre = np.array(p["centre"][:d])
    r = x - centre
    share = 1.0 / (1.0 + math.exp(-(tau - 0.5) / 0.07))  # platen motion taken up by the main band
    nucleation = math.exp(-(((tau - 0.28) / 0.13) ** 2))  # parallel bands, both directions, then gone
    rate = -platen_rate(p["v_bc"], H)  # -D22 of the boundary estimate (eq. 17)
    v = np.zeros_like(x)
    # the platens' approach is shared: main band 0.8 share, parallel bands 0.67 nucleation, the rest homogeneous
    d22 = -max(1.0 - 0.8 * share - 0.666 * nucleation, 0.1) * rate
    d11 = -d22 * (0.9 + 0.3 * share)
    v[:, 0] = d11 * r[:, 0]
    v[:, 1] = d22 * r[:, 1]
    if d == 3:
        v[:, 2] = 0.0
    b = math.radians(p["angle"])
    T = p["thickness"]
    lam0 = 2.0 * p["v_bc"] / (T * math.cos(b))
    for sign, ang in ((1.0, b), (-1.0, math.pi - b)):  # the conjugate band is the mirror image: -lam
        n = np.zeros(d)
        tv = np.zeros(d)
        n[0], n[1] = math.cos(ang), math.sin(ang)
        tv[0], tv[1] = math.sin(ang), -math.cos(ang)
        s = r @ n
        for off in (-0.3 * p["W0"], 0.0, 0.3 * p["W0"]):
            lam = sign * 0.2 * nucleation * lam0 * (1.0 if sign > 0 else 0.85)
            if sign > 0 and off == 0.0:
                lam += 0.8 * share * lam0
            half = 0.5 * T * (1.0 if (sign > 0 and off == 0.0) else 0.6)
            if lam != 0.0:
                v += lam * np.clip(s - off, -half, half)[:, None] * tv[None, :]
    if noise:
        sig = 0.01 * p["v_bc"] * np.where(rattler, 40.0, 1.0)
        v += rng.normal(size=x.shape) * sig[:, None]
    return v


def make_demo_run(
    out,
    *,
    n_particles: int = 2500,
    n_steps: int = 12,
    count: int = 1500,
    mode: str = "persistent",
    dim: int = 2,
    band_angle: float = 55.0,
    band_thickness_d: float = 10.0,
    edge_diameters: float = 4.0,
    final_strain: float = 0.12,
    rattler_fraction: float = 0.03,
    scalars: bool = True,
    seed: int = 0,
    progress: bool = False,
) -> Path:
    """Write a small synthetic biaxial-like run folder with `reftri.Tracker`; returns its path.

    A W0 x H0 = 1 x 2 specimen (3D: 1 x 2 x 0.3, vertical y) of random disks is
    compressed by platens moving at v_bc each (10 % axial strain per second, like
    the paper's virtual time). A shear band with normal at `band_angle` deg
    (theta convention: theta_max = band_angle in it) and `band_thickness_d` mean
    diameters nucleates: parallel bands in both conjugate directions (tau = t/T
    about 0.3), then the one through the centre takes over (tau > 0.5), from the
    ideal band field v = lam clip(x . n, -T/2, T/2) t (method.md eqs. 12-13).
    Rattlers (`rattler_fraction`, coordination 1, excluded) get 40x the velocity
    noise, which shows in the Delaunay simplices (figs. 13, 14). The platens'
    approach is shared between the bands and a homogeneous compression, so the
    whole-specimen mean D22 follows -2 v_bc/H; the 'middle' window, crossed by the
    band, is more compressive (the demo has no bulging sides). With `scalars`,
    the boundary columns axial_strain, volumetric_strain, stress_ratio, H, W, v_bc
    and area_fraction (and D22_bc, which the Tracker derives) are synthetic but shaped like a dense specimen's
    (peak then softening; contraction then dilation, volumetric_strain compaction positive as
    in `reftri.io.schema`; axial_strain is negative in compression).
    """
    from reftri import Box, Frame
    from reftri.io.sinks import run_folder_tracker

    out = Path(out)
    rng = np.random.default_rng(seed)
    W0, H0, Z0 = 1.0, 2.0, 0.3
    vol = W0 * H0 * (Z0 if dim == 3 else 1.0)
    a = (vol / n_particles) ** (1.0 / dim)  # lattice spacing
    axes = [np.arange(0.5 * a, L, a) for L in ((W0, H0) if dim == 2 else (W0, H0, Z0))]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, dim)
    x = grid + rng.uniform(-0.25 * a, 0.25 * a, grid.shape)
    n = x.shape[0]
    radii = 0.5 * a * rng.uniform(0.7, 1.0, n)
    ids = np.arange(n, dtype=np.int64) * 2 + 1
    rattler = rng.random(n) < rattler_fraction
    coordination = np.where(rattler, 1, 4)
    d_mean = 2.0 * radii.mean()
    v_bc = 0.05 * H0  # 2 v_bc / H0 = 0.1 per second
    T = final_strain * H0 / (2.0 * v_bc)
    p = {"T": T, "H0": H0, "W0": W0, "v_bc": v_bc, "centre": (0.5 * W0, 0.5 * H0, 0.5 * Z0),
         "angle": band_angle, "thickness": band_thickness_d * d_mean}
    regions = {"middle": Box((0.15 * W0, 0.25 * H0), (0.85 * W0, 0.75 * H0))}
    tracker = run_folder_tracker(edge_length=edge_diameters * d_mean, count=count, out=str(out), regions=regions,
                                 mode=mode, seed=seed, overwrite=True)
    times = np.linspace(0.0, T, n_steps)
    it = range(n_steps)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="demo run", unit="step", file=sys.stderr)
    for k in it:
        t = float(times[k])
        v = _demo_field(x, t, p, rng, rattler)
        H = H0 - 2.0 * v_bc * t
        e = 2.0 * v_bc * t / H0  # compressive axial strain magnitude
        sc = {}
        if scalars:
            ratio = 1.0 + 2.2 * (1.0 - math.exp(-e / 0.008)) * (0.55 + 0.45 * math.exp(-max(e - 0.03, 0.0) / 0.025))
            ed = max(e - 0.004, 0.0)
            ev = 0.5 * e - 0.9 * ed * ed / (ed + 0.01)  # compaction positive (as schema): contraction, then dilation
            Wt = float(np.ptp(x[:, 0]) + 2 * radii.mean())
            area = float(np.sum(np.pi * radii ** 2)) if dim == 2 else float(np.sum(4.0 / 3.0 * np.pi * radii ** 3))
            sc = {"axial_strain": -e, "volumetric_strain": ev, "stress_ratio": ratio, "H": H, "W": Wt,
                  "v_bc": v_bc,  # the Tracker adds D22_bc = -2 v_bc/H (eq. 17, reftri.core.boundary)
                  "area_fraction": area / (Wt * H * (Z0 if dim == 3 else 1.0))}
        frame = Frame(ids, x.copy(), v, radii, time=t, step=k * 1000, source=f"demo step {k}",
                      extra={"coordination": coordination})
        tracker.step(frame, scalars=sc)
        if k + 1 < n_steps:  # move the particles with the smooth field to the next output
            dt = (times[k + 1] - t) / 4.0
            for j in range(4):
                x = x + dt * _demo_field(x, t + j * dt, p, rng, rattler, noise=False)
    tracker.close({"demo": {"band_angle": band_angle, "band_thickness": p["thickness"],
                            "band_thickness_d": band_thickness_d, "mean_diameter": d_mean, "dim": dim}})
    return out
