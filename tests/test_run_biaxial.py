"""scripts/run-biaxial: its exit status says whether the run and its validation passed (issue #14, item 4).

A real (tiny) YADE run of the shipped scene; the environment is the one running these tests (two small
wrappers stand in for the venv's `python` and `reftri` so that this checkout's package is the one run).
"""
from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT, YADE

pytestmark = [pytest.mark.yade, pytest.mark.slow,
              pytest.mark.skipif(YADE is None, reason="YADE is not installed (/usr/bin/yade absent)")]


def venv_wrappers(tmp: Path) -> Path:
    """A folder with bin/python and bin/reftri running this interpreter on this checkout's package."""
    bin_ = tmp / "venv" / "bin"
    bin_.mkdir(parents=True)
    plugin = ROOT / "plugin"
    for name, cmd in (("python", f'exec "{sys.executable}" "$@"'),
                      ("reftri", f'exec "{sys.executable}" -m reftri "$@"')):
        p = bin_ / name
        p.write_text(f'#!/bin/sh\nPYTHONPATH="{plugin}${{PYTHONPATH:+:$PYTHONPATH}}"; export PYTHONPATH\n{cmd}\n')
        p.chmod(p.stat().st_mode | stat.S_IEXEC)
    return bin_.parent


def run_script(tmp: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, REFTRI_VENV=str(venv_wrappers(tmp)), REFTRI_SKIP_SETUP="1")
    return subprocess.run(["bash", str(ROOT / "scripts" / "run-biaxial"), *args], capture_output=True, text=True,
                          timeout=600, env=env)


def test_failed_validation_fails_the_script(tmp_path):
    out = tmp_path / "run"
    cp = run_script(tmp_path, "--n", "120", "--outputs", "5", "--strain", "0.02", "--out", str(out), "--quiet")
    text = cp.stdout + cp.stderr
    assert (out / "stats.csv").exists(), text[-3000:]
    # the validation's own verdict, independently
    val = subprocess.run([str(tmp_path / "venv" / "bin" / "reftri"), "validate", str(out)], capture_output=True,
                         text=True, timeout=300)
    assert val.returncode in (0, 1), val.stderr
    assert "median middle-D22 / D22_bc" in cp.stdout  # the validation table is printed
    assert (out / "figures" / "index.html").exists()  # inspect ran after it
    assert cp.returncode == val.returncode, text[-3000:]
    if val.returncode == 1:  # what this tiny run gives here: median 1.05 (a few hundred grains, 2 % strain)
        assert "validation FAILED" in cp.stdout and "its validation FAILED" in cp.stdout
    else:
        assert "the run and its validation PASSED" in cp.stdout


def test_failed_run_fails_the_script(tmp_path):
    cp = run_script(tmp_path, "--n", "not-a-number", "--out", str(tmp_path / "run"))
    assert cp.returncode != 0
    assert "the YADE run failed" in cp.stderr and "median" not in cp.stdout
