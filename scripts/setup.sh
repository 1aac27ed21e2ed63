#!/usr/bin/env bash
# One idempotent setup: system libraries, a virtual environment at .venv, torch, and liphys.
#
#   LIPHYS_TORCH   pip requirement for torch (default: torch==2.13.0, the CPU build this
#                  project is tested with). On a CUDA machine use, for example,
#                  LIPHYS_TORCH="torch==2.13.0" with that machine's CUDA wheel index
#                  configured for pip (PIP_EXTRA_INDEX_URL), or LIPHYS_TORCH=torch.
#   PYTHON         interpreter used to create the venv (default: python3)
#
# With torch 2.13 the open3d extra (open3d-cpu, the reference implementation the ops
# tests compare against) is installed too.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
LIPHYS_TORCH=${LIPHYS_TORCH:-torch==2.13.0}

# pysplishsplash's bundled libGLU needs the system GL dispatch library (libglvnd0, libgl1).
need_apt=()
# open3d-cpu (the reference CConv the tests compare against) needs libusb-1.0-0.
# Mitsuba's llvm_ad_rgb variant (liphys generate video --variant llvm_ad_rgb) needs LLVM 19.
for pkg in libglvnd0 libgl1 libusb-1.0-0 libllvm19; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing Debian packages: ${need_apt[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
    else
        echo "setup: missing system packages ${need_apt[*]}; install them (apt-get install ${need_apt[*]})" >&2
        exit 1
    fi
fi

if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$PYTHON" -m venv .venv
fi
# A venv set up from the same pyproject.toml, this script and the same torch requirement is
# current: skip pip (its resolve and the editable build cost 10-45 s on every `make test`).
# The stamp is written only after everything below has succeeded.
stamp_of() { cat pyproject.toml scripts/setup.sh; echo "$LIPHYS_TORCH"; .venv/bin/python -V; }
stamp=$(stamp_of | sha256sum | cut -d' ' -f1)
if [ "$(cat .venv/.liphys-setup 2>/dev/null)" = "$stamp" ] \
    && .venv/bin/python -c "import liphys, torch; from liphys.ops import _fused; _fused.available()" 2>/dev/null; then
    # (the import also builds the fused kernels where torch's cache lost them)
    echo "setup: .venv is current (delete .venv/.liphys-setup to reinstall)"
    exit 0
fi
rm -f .venv/.liphys-setup
PIP=(.venv/bin/python -m pip --disable-pip-version-check -q)
"${PIP[@]}" install --upgrade pip >/dev/null
# torch first, so that the project's range is satisfied by the chosen build and pip
# never pulls a multi-GB CUDA build on a CPU machine.
"${PIP[@]}" install "$LIPHYS_TORCH"
# Open3D's CPU wheel is built for torch 2.13 exactly: add it only beside that torch.
extras="dev"
if .venv/bin/python -c "import torch, sys; sys.exit(not torch.__version__.startswith('2.13.'))"; then
    extras="dev,open3d"
fi
"${PIP[@]}" install -e ".[$extras]"
# Build the fused CPU kernels of liphys.ops once now (torch caches the build).
.venv/bin/python -c "from liphys.ops import _fused; assert _fused.available()" \
    || echo "setup: fused CConv kernels not built; liphys.ops uses its plain torch path" >&2
.venv/bin/python -c "import liphys, torch; print(f'setup: liphys {liphys.__version__}, torch {torch.__version__}, CUDA {torch.cuda.is_available()}')"
echo "$stamp" > .venv/.liphys-setup
