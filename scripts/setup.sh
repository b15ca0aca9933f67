#!/usr/bin/env bash
# One-time (idempotent) set-up of a fresh machine: Debian packages the tests and the
# firmware need, then a virtual environment with the project and its dev extra.
# Usage: bash scripts/setup.sh            (everything)
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(chromium gcc-avr avr-libc arduino-core-avr libsimavr-dev build-essential)

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    echo "setup: installing Debian packages: ${missing[*]}"
    apt-get update -q
    # --no-install-recommends: otherwise arduino-core-avr drags in the Java IDE (~200 MB).
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}"
  else
    echo "##########################################################################"
    echo "setup: NOT ROOT: cannot install Debian packages: ${missing[*]}"
    echo "setup: browser, firmware and simulator tests will SKIP on this machine."
    echo "##########################################################################"
  fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install -q -U pip
  .venv/bin/python -m pip install -q -e ".[dev]"
  rm -f .venv/.installed-*
  touch "$stamp"
fi
echo "setup: ready (.venv)"
