#!/usr/bin/env bash
# Installs what is missing, idempotently: Debian yade, liggghts, paraview, xvfb, python3-numba (needs root or sudo),
# and a virtual environment .venv made from /usr/bin/python3 with --system-site-packages
# (YADE runs on the system Python; the venv adds meshio, pyvista, pytest, tqdm, ovito and reftri itself).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${REFTRI_VENV:-$ROOT/.venv}"
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi

missing=()
[ -x /usr/bin/yade ] || missing+=(yade)
[ -x /usr/bin/liggghts ] || missing+=(liggghts)
command -v pvpython >/dev/null 2>&1 || missing+=(paraview)
command -v xvfb-run >/dev/null 2>&1 || missing+=(xvfb)   # Debian's ParaView 5.11 renders only with an X server
/usr/bin/python3 -c "import numba" >/dev/null 2>&1 || missing+=(python3-numba)   # compiled kernels: 3D shear, sampler, dump parser
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing Debian packages: ${missing[*]} (about 2.4 GB, a few minutes)"
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q "${missing[@]}"
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV from /usr/bin/python3 (--system-site-packages)"
  /usr/bin/python3 -m venv --system-site-packages "$VENV"
fi
# keep the system numpy/scipy/matplotlib that YADE's compiled modules were built against
CONSTRAINTS="$VENV/constraints.txt"
/usr/bin/python3 - > "$CONSTRAINTS" <<'PY'
import importlib
for name in ("numpy", "scipy", "matplotlib"):
    try:
        print(f"{name}=={importlib.import_module(name).__version__}")
    except ImportError:
        pass
PY
# [test] for the test suite; [ovito] for OVITO's AtomicStrainModifier beside reftri (bench, fields tests)
EXTRAS="test,ovito"
STAMP="$VENV/.reftri-installed"
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ] || [ "$(cat "$STAMP")" != "$EXTRAS" ]; then
  echo "setup: installing Python dependencies into $VENV"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -c "$CONSTRAINTS" -e "$ROOT[$EXTRAS]"
  echo "$EXTRAS" > "$STAMP"
fi
# compile the numba kernels once (about 15 s the first time; cached next to the sources afterwards)
"$VENV/bin/python" -c "from reftri.core.compiled import warm_up; warm_up()" \
  || echo "setup: numba kernels not compiled (numba missing?): the sampler falls back to scipy's cKDTree"
"$VENV/bin/python" -c "import reftri.io.fastparse as f; f.warm_up()" >/dev/null 2>&1 || true
