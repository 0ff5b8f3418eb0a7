"""Compile the core's numba kernels ahead of a run (scripts/setup.sh calls `warm_up`).

numba compiles a kernel at its first call and caches it beside the sources; a first run would spend its first
step compiling (5-10 s on the machine this was written on). Nothing in the package imports this module.
"""
from __future__ import annotations

import numpy as np

from reftri.core.neighbours import SnapIndex, numba_kernels
from reftri.core.sampling import sample_simplices
from reftri.core.stats import CellGrid, ParticleBlocks
from reftri.core.tiling import material_volumes


def warm_up() -> bool:
    """Compile (or load from numba's cache) every kernel of the sampler, the area means (also the regression
    area mean's) and the particle-block errors, 2D and 3D, dense and hashed grids; False without numba."""
    if numba_kernels(work=None) is None:
        return False

    rng = np.random.default_rng(0)
    for d in (2, 3):
        x = rng.random((400, d)) * 8
        r = np.full(400, 0.3)
        for far in (False, True):
            y = x.copy()
            if far:
                y[0] = 1e9  # hashed grids
            sample_simplices(y, r, 2.0, 20, seed=1, warn=False)
            sample_simplices(y, r, 2.0, 20, seed=1, warn=False, prefer_large=1.0)
            SnapIndex(y, np.arange(400), 0.5).query(y[:5])
        material_volumes(CellGrid.geometry(x, 2.0), x, 0.3)
        s = sample_simplices(x, r, 2.0, 60, seed=1, warn=False)
        pb = ParticleBlocks(x, np.sin(x), s, cell=2.0, use_numba=True)  # the particle-block errors
        rows, a = np.arange(len(s)), np.full(len(s), 1.0 / max(len(s), 1))
        pb.sem_columns(rows, a, np.eye(d)[None])
        pb.sem_columns(rows, a, np.eye(d)[None], strata=np.arange(len(s)) % 3)
        from reftri.core import _regression_numba  # the regression area mean (3D's default)

        _regression_numba.regression_fit(np.arange(40, dtype=np.int64) % 2, x[:40].copy(), np.ones((40, 2)),
                                         np.ones(2), np.zeros((2, d)), 8.0)
    return True
