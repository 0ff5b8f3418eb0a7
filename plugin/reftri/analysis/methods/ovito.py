"""OVITO's atomic strain (``ovito.modifiers.AtomicStrainModifier``), when the optional ``ovito`` package is installed.

The least-squares fit of Falk & Langer over the neighbours within a cutoff of
each particle in the REFERENCE configuration, F = W V^-1 with V = sum dx0 dx0^T,
W = sum dx1 dx0^T (the same fit as `lsq`, but of the deformation gradient from
frame 0 to frame 1, in OVITO's compiled, multi-threaded code). Installed by
``pip install ovito`` (the optional extra ``reftri[ovito]``); never a hard
dependency: without it the estimator reports `MethodUnavailable`.

What it is given: the two configurations (from one frame with velocities, the
states x -/+ v h/2 with a small h), the cutoff ``cutoff`` x the mean spacing (the
same length unit as `lsq`), a non-periodic cell around the particles (2D cells
for 2D frames), nothing else: no radii, no coordination (OVITO has no rattler
rule). Its F becomes the central-difference L at the midpoint of method.md
eq. 7: with A = L dt, F = (I - A/2)^-1 (I + A/2), i.e. A = 2 (F - I)(F + I)^-1,
exact for a linear field and comparable with every other two-frame estimator.

Facts this adapter relies on (OVITO 3.15, checked here): particles with fewer
than d neighbours or a singular V are "invalid" (``select_invalid_particles``;
OVITO sets F = 0 there): they are flagged, never scored. The thread count is
OVITO's own (all cores, or the ``OVITO_THREAD_COUNT`` environment variable
read at import).
"""
from __future__ import annotations

import os
from typing import Any, Dict, Tuple

import numpy as np

from ._common import Estimator, MotionData


def _ovito_available() -> Tuple[bool, str]:
    try:
        import ovito  # noqa: F401
    except Exception as exc:  # ImportError, or a broken Qt install
        return False, f"the optional 'ovito' package is not importable ({type(exc).__name__}: {exc}); pip install ovito"
    return True, ""


def _collection(x: np.ndarray, lo: np.ndarray, span: np.ndarray, two_d: bool):
    from ovito.data import DataCollection, Particles, SimulationCell

    n = x.shape[0]
    dc = DataCollection()
    cell = SimulationCell(pbc=(False, False, False))
    m = np.zeros((3, 4))
    m[0, 0], m[1, 1] = span[0], span[1]
    m[2, 2] = span[2] if not two_d else 1.0
    m[:, 3] = lo if not two_d else (lo[0], lo[1], -0.5)
    cell[...] = m
    cell.is2D = two_d
    dc.objects.append(cell)
    p = Particles(count=n)
    pos = np.zeros((n, 3))
    pos[:, : x.shape[1]] = x
    p.create_property("Position", data=pos)
    p.create_property("Particle Identifier", data=np.arange(n, dtype=np.int64))
    dc.objects.append(p)
    return dc


def ovito_deformation_gradient(x0: np.ndarray, x1: np.ndarray, cutoff: float) -> Tuple[np.ndarray, np.ndarray]:
    """OVITO's F (N, d, d) from x0 to x1 with neighbours within `cutoff` of x0; and its validity (N,)."""
    from ovito.modifiers import AtomicStrainModifier
    from ovito.pipeline import Pipeline, StaticSource

    d = x0.shape[1]
    both = np.concatenate([x0, x1])
    lo3 = np.zeros(3)
    span3 = np.ones(3)
    lo3[:d] = both.min(axis=0) - cutoff
    span3[:d] = both.max(axis=0) - both.min(axis=0) + 2 * cutoff
    ref = _collection(x0, lo3, span3, d == 2)
    cur = _collection(x1, lo3, span3, d == 2)
    pipe = Pipeline(source=StaticSource(data=cur))
    pipe.modifiers.append(AtomicStrainModifier(
        cutoff=float(cutoff), reference=StaticSource(data=ref), output_deformation_gradients=True,
        output_strain_tensors=False, select_invalid_particles=True, minimum_image_convention=False))
    out = pipe.compute()
    F9 = np.asarray(out.particles["Deformation Gradient"])  # (N, 9), column-major: XX YX ZX XY YY ZY XZ YZ ZZ
    F3 = F9.reshape(-1, 3, 3).transpose(0, 2, 1)
    sel = out.particles.get("Selection")
    invalid = np.zeros(F9.shape[0], bool) if sel is None else np.asarray(sel) != 0
    return F3[:, :d, :d], ~invalid


def central_L(F: np.ndarray, dt: float) -> np.ndarray:
    """L of the central difference (method.md eq. 7) from the map F over dt: L dt = 2 (F - I)(F + I)^-1."""
    d = F.shape[-1]
    eye = np.eye(d)
    return 2.0 * np.linalg.solve(np.swapaxes(F + eye, -1, -2), np.swapaxes(F - eye, -1, -2)).swapaxes(-1, -2) / dt


class OvitoAtomicStrain(Estimator):
    """OVITO's AtomicStrainModifier (see the module docstring); knob ``cutoff`` in mean spacings."""

    name = "ovito"
    supports_points = False

    @classmethod
    def defaults(cls) -> Dict[str, Any]:
        return dict(cutoff=4.0, increment=1e-3)

    @classmethod
    def available(cls) -> Tuple[bool, str]:
        return _ovito_available()

    def _compute(self, data: MotionData, q: np.ndarray, at_particles: bool):
        d = data.dim
        rc = float(self.params["cutoff"]) * data.spacing
        if data.x0 is not None:
            x0, x1, dt = data.x0, data.x1, float(data.dt)
        else:  # one frame with velocities: two states a small step apart about x
            vmax = float(np.abs(data.v).max()) or 1.0
            dt = float(self.params["increment"]) * data.d50 / vmax
            x0, x1 = data.x - 0.5 * dt * data.v, data.x + 0.5 * dt * data.v
        F, ok = ovito_deformation_gradient(x0, x1, rc)
        ok &= np.isfinite(F).all(axis=(1, 2))
        L = np.full_like(F, np.nan)
        with np.errstate(invalid="ignore", divide="ignore"):
            L[ok] = central_L(F[ok], dt)
        info = {"cutoff_length": rc, "n_invalid_ovito": int((~ok).sum()),
                "threads": os.environ.get("OVITO_THREAD_COUNT", "all")}
        return L, ok, ok.astype(np.int64), info
