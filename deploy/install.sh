#!/usr/bin/env bash
# Install auv-stack on the robot without docker (idempotent; run it again to upgrade):
#   - system user `auv` (group dialout for the serial port),
#   - a virtual environment with the project under /opt/auv-stack/venv (no dev extra),
#   - configuration under /etc/auv (never overwritten once there),
#   - the systemd units, enabled through auv.target.
#
# Usage (as root, from a checkout):  sudo bash deploy/install.sh [--start] [--python PY]
#   --start        (re)start the stack now (default: only enable it for the next boot)
#   --python PY    interpreter for the venv (default: python3.11, else python3 if >= 3.11)
#   --no-systemd   skip the units (e.g. in a chroot or a container build)
set -euo pipefail

PREFIX=/opt/auv-stack
CONF=/etc/auv
UNIT_DIR=/etc/systemd/system
SRC=$(cd "$(dirname "$0")/.." && pwd)
START=0
SYSTEMD=1
PY=""

while [ $# -gt 0 ]; do
  case "$1" in
    --start) START=1 ;;
    --no-systemd) SYSTEMD=0 ;;
    --python) PY="$2"; shift ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    *) echo "install: unknown option $1" >&2; exit 2 ;;
  esac
  shift
done

say() { echo "install: $*"; }

if [ "$(id -u)" != 0 ]; then
  echo "install: must run as root (sudo bash deploy/install.sh)" >&2
  exit 1
fi

# ---- interpreter ----------------------------------------------------------------------
if [ -z "$PY" ]; then
  PY=$(command -v python3.11 || command -v python3 || true)
fi
if [ -z "$PY" ] || ! "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "install: need Python >= 3.11 with venv (apt-get install python3 python3-venv)" >&2
  exit 1
fi

# ---- user -----------------------------------------------------------------------------
if ! getent group dialout >/dev/null; then
  groupadd --system dialout
fi
if ! id -u auv >/dev/null 2>&1; then
  say "creating system user auv"
  useradd --system --user-group --groups dialout \
    --home-dir /var/lib/auv --no-create-home --shell /usr/sbin/nologin auv
elif ! id -nG auv | tr ' ' '\n' | grep -qx dialout; then
  usermod -a -G dialout auv
fi

# ---- virtual environment and the project ----------------------------------------------
install -d -m 0755 "$PREFIX" "$PREFIX/share/doc"
if [ ! -x "$PREFIX/venv/bin/python" ]; then
  say "creating $PREFIX/venv with $PY"
  "$PY" -m venv "$PREFIX/venv"
fi
"$PREFIX/venv/bin/python" -m pip install -q --disable-pip-version-check -U pip
# Dependencies as declared, then this checkout's code even if the version did not change.
"$PREFIX/venv/bin/python" -m pip install -q --disable-pip-version-check "$SRC"
"$PREFIX/venv/bin/python" -m pip install -q --disable-pip-version-check \
  --no-deps --force-reinstall "$SRC"
install -m 0644 "$SRC/deploy/README.md" "$PREFIX/share/doc/deploy.md"
say "installed $("$PREFIX/venv/bin/python" -m pip show auv-stack | sed -n 's/^Version: //p')"

# ---- configuration (kept if present) --------------------------------------------------
install -d -o root -g auv -m 0750 "$CONF" "$CONF/zenoh" "$CONF/certs"
# The dashboard's generated API token (dashboard.token_file, relative to the config).
install -d -o auv -g auv -m 0700 "$CONF/.auv"

install_new() { # install_new SRC DST MODE: never overwrite an edited file; drop a .new
  local src=$1 dst=$2 mode=$3
  if [ ! -e "$dst" ]; then
    install -o root -g auv -m "$mode" "$src" "$dst"
    say "wrote $dst"
  elif ! cmp -s "$src" "$dst"; then
    install -o root -g auv -m "$mode" "$src" "$dst.new"
    say "kept $dst (the shipped version is $dst.new)"
  fi
}

if [ -f "$SRC/config/auv0.toml" ]; then
  install_new "$SRC/config/auv0.toml" "$CONF/auv0.toml" 0640
elif [ ! -e "$CONF/auv0.toml" ]; then
  printf '# auv-stack robot configuration: empty = the SPEC defaults.\n' >"$CONF/auv0.toml"
  chown root:auv "$CONF/auv0.toml"
  chmod 0640 "$CONF/auv0.toml"
  say "wrote an empty $CONF/auv0.toml (defaults)"
fi
# the rule-base files the robot file names (rules = "rules-auv0.toml"), next to it
for rules in "$SRC"/config/rules-*.toml; do
  if [ -f "$rules" ]; then
    install_new "$rules" "$CONF/$(basename "$rules")" 0640
  fi
done
install_new "$SRC/deploy/zenoh/router.json5" "$CONF/zenoh/router.json5" 0640
install_new "$SRC/deploy/zenoh/router-tls-acl.json5" "$CONF/zenoh/router-tls-acl.json5" 0640

if [ ! -e "$CONF/env" ]; then
  cat >"$CONF/env" <<'ENV'
# Environment of every auv-stack unit: AUV_<SECTION>__<KEY>=value overrides one key of
# /etc/auv/auv0.toml. Values are TOML values when they parse as one (lists in brackets).
# The Arduino's serial port (USB-serial adapters: ttyUSB0, native USB boards: ttyACM0):
AUV_BRIDGE__PORT=/dev/ttyUSB0
# Open the bus to the WiFi over mutual TLS with access control (see deploy/README.md):
#AUV_BUS__ROUTER_CONFIG=/etc/auv/zenoh/router-tls-acl.json5
ENV
  chown root:auv "$CONF/env"
  chmod 0640 "$CONF/env"
  say "wrote $CONF/env"
fi

# ---- systemd --------------------------------------------------------------------------
if [ "$SYSTEMD" = 1 ]; then
  for unit in "$SRC"/deploy/systemd/*.service "$SRC"/deploy/systemd/*.target; do
    install -m 0644 "$unit" "$UNIT_DIR/$(basename "$unit")"
  done
  if [ -d /run/systemd/system ]; then
    systemctl daemon-reload
    systemctl enable auv.target auv-router.service auv-bridge.service auv-sensing.service \
      auv-planner.service auv-actuation.service auv-dashboard.service
    if [ "$START" = 1 ]; then
      systemctl restart auv.target
      say "started: systemctl status 'auv-*'   logs: journalctl -u 'auv-*' -f"
    else
      say "enabled for the next boot; start now with: systemctl start auv.target"
    fi
  else
    say "systemd is not running here: units copied to $UNIT_DIR, not enabled"
  fi
fi
say "done"
