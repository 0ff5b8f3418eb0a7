"""Rendering without a display: whether pyvista can render offscreen here, and ParaView's pvpython on a run folder.

`pyvista_available` probes VTK once per process; `paraview_script` is the pvpython script shipped with the package
(`paraview_state.py`, beside this module), `paraview_command` the command line that runs it offscreen (under
`xvfb-run -a` where ParaView needs an X display), `run_paraview` runs it on a run folder. Importing this module
imports neither pyvista, vtk nor ParaView.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

_PYVISTA_OK: Optional[Tuple[bool, str]] = None
_SET_EGL = False  #: whether pyvista_available set VTK_DEFAULT_OPENGL_WINDOW (not passed on to ParaView)


def pyvista_available() -> Tuple[bool, str]:
    """Whether pyvista can render offscreen here, and why not.

    VTK 9.4 and later fall back to EGL or OSMesa without an X display; older VTK
    needs a display (or xvfb), so without one a probe render runs in a subprocess
    first (a failed render there crashes the probe, not this process).
    """
    global _PYVISTA_OK
    if _PYVISTA_OK is not None:
        return _PYVISTA_OK
    try:
        import pyvista  # noqa: F401
        from vtkmodules.vtkCommonCore import vtkVersion
    except Exception as exc:
        _PYVISTA_OK = (False, f"pyvista not importable ({exc})")
        return _PYVISTA_OK
    headless = sys.platform.startswith("linux") and not os.environ.get("DISPLAY") \
        and not os.environ.get("WAYLAND_DISPLAY")
    if headless:
        # prefer EGL over trying X first (avoids a "bad X server connection" warning per window)
        global _SET_EGL
        if "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ:
            os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"
            _SET_EGL = True
        major, minor = vtkVersion.GetVTKMajorVersion(), vtkVersion.GetVTKMinorVersion()
        if (major, minor) < (9, 4):
            code = ("import pyvista as pv; p = pv.Plotter(off_screen=True, window_size=(40, 40)); "
                    "p.add_mesh(pv.Sphere()); p.screenshot(None, return_img=True); print('ok')")
            try:
                cp = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
                ok = cp.returncode == 0 and "ok" in cp.stdout
            except Exception:
                ok = False
            if not ok:
                _PYVISTA_OK = (False, "VTK cannot render without a display here (install xvfb and call "
                                      "pyvista.start_xvfb(), or run under xvfb-run)")
                return _PYVISTA_OK
    _PYVISTA_OK = (True, "")
    return _PYVISTA_OK


def paraview_script() -> Path:
    """Path of the pvpython script shipped with the package (plugin/reftri/viz/paraview_state.py)."""
    return Path(__file__).resolve().parent / "paraview_state.py"


def paraview_command(*script_args: str, pvpython: Optional[str] = None) -> List[str]:
    """The command line running paraview_state.py with pvpython, offscreen.

    `--force-offscreen-rendering` is enough where ParaView is built with EGL or
    OSMesa. Debian's ParaView needs an X display even then, so without DISPLAY
    the command runs under `xvfb-run -a` when that is installed.
    """
    exe = pvpython or shutil.which("pvpython")
    if exe is None:
        raise FileNotFoundError("pvpython not found (install ParaView)")
    cmd = [exe, "--force-offscreen-rendering", str(paraview_script()), *map(str, script_args)]
    if sys.platform.startswith("linux") and not os.environ.get("DISPLAY") and shutil.which("xvfb-run"):
        cmd = [shutil.which("xvfb-run"), "-a", *cmd]
    return cmd


def run_paraview(run_dir, *, screenshot=None, dump_arrays=None, state=None, step: Optional[int] = None,
                 timeout: float = 180, extra: Sequence[str] = ()) -> subprocess.CompletedProcess:
    """Run paraview_state.py on a run folder (screenshot PNG, array dump JSON, state file)."""
    args: List[str] = [str(run_dir)]
    if screenshot is not None:
        args += ["--screenshot", str(screenshot)]
    if dump_arrays is not None:
        args += ["--dump-arrays", str(dump_arrays)]
    if state is not None:
        args += ["--state", str(state)]
    if step is not None:
        args += ["--step", str(step)]
    args += list(extra)
    env = dict(os.environ)
    if _SET_EGL:  # our choice for pyvista's VTK; ParaView's own VTK aborts on it
        env.pop("VTK_DEFAULT_OPENGL_WINDOW", None)
    return subprocess.run(paraview_command(*args), capture_output=True, text=True, timeout=timeout, env=env)
