#!/usr/bin/env bash
# Create the SEPARATE virtual environment that runs bench/fuzzylite_peer.py.
#
# pyfuzzylite 8 pins numpy < 2, while the project needs numpy >= 2, so it must never be
# installed into the project's .venv. This venv holds only pyfuzzylite (and the numpy it
# wants); bench/planner.py talks to it through a subprocess (JSON on stdin/stdout).
#
# Usage: bash bench/peers_setup.sh            (idempotent)
# The venv goes to $AUV_PEERS_VENV, default ~/.cache/auv-stack/fuzzylite-venv (outside the
# work tree, so no tool of the project scans it). bench/planner.py looks there too.
set -euo pipefail

VENV=${AUV_PEERS_VENV:-$HOME/.cache/auv-stack/fuzzylite-venv}
PY=${PYTHON:-python3}
PYFUZZYLITE_VERSION=${PYFUZZYLITE_VERSION:-8.0.6}

"$PY" -c 'import sys, tomllib; assert sys.version_info >= (3, 11)' 2>/dev/null || {
  echo "peers_setup: $PY must be Python >= 3.11 (fuzzylite_peer.py reads TOML with tomllib)" >&2
  exit 1
}
if [ ! -x "$VENV/bin/python" ]; then
  mkdir -p "$(dirname "$VENV")"
  "$PY" -m venv "$VENV"
fi
if ! "$VENV/bin/python" -c "import fuzzylite, sys; sys.exit(fuzzylite.__version__ != '$PYFUZZYLITE_VERSION')" 2>/dev/null; then
  "$VENV/bin/python" -m pip install -q -U pip
  "$VENV/bin/python" -m pip install -q "pyfuzzylite==$PYFUZZYLITE_VERSION"
fi
"$VENV/bin/python" -c 'import fuzzylite, numpy; print(f"peers_setup: ready: pyfuzzylite {fuzzylite.__version__}, numpy {numpy.__version__} in '"$VENV"'")'
