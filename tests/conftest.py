"""Shared fixtures and helpers for the reftri tests."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
YADE = shutil.which("yade") or ("/usr/bin/yade" if os.path.exists("/usr/bin/yade") else None)
PVPYTHON = shutil.which("pvpython")


def packing(n: int, d: int, seed: int = 0, spacing: float = 1.0):
    """A jittered lattice of n points in d dimensions with radii 0.35-0.5 x spacing."""
    rng = np.random.default_rng(seed)
    side = int(np.ceil(n ** (1.0 / d)))
    grid = np.stack(np.meshgrid(*[np.arange(side)] * d, indexing="ij"), -1).reshape(-1, d)[:n].astype(float)
    x = (grid + rng.uniform(-0.2, 0.2, grid.shape)) * spacing
    r = rng.uniform(0.35, 0.5, n) * spacing
    return x, r


def run_yade(script: Path, *args: str, timeout: float = 600, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run a script in real YADE with this interpreter (the venv sees reftri)."""
    if YADE is None:
        pytest.skip("YADE is not installed (/usr/bin/yade absent)")
    cmd = [sys.executable, YADE, "-n", "-j1", "-x", str(script), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
