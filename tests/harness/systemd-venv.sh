#!/bin/bash
# ewbd test harness: the service's venv for the systemd guest, built the way README
# "Installing on a bench PC" step 1 says (`python3 -m venv /opt/ewbd/venv` from the SYSTEM Python,
# then `pip install .`) but on the host and cached, because the guest has no network and builds
# slowly. It is built in a private mount namespace in which the cache directory is mounted at
# /opt/ewbd: the venv's paths (bin/python3, the console scripts' #! lines) are /opt/ewbd/venv/...,
# as on the bench PC, and the host's /opt is not touched. with-systemd.sh bind-mounts the cached
# directory at /opt/ewbd/venv in the guest.
#
#   systemd-venv.sh REPO        prints the host path of the venv (.../opt-ewbd/venv)
#
# Rebuilt from scratch when pyproject.toml changes; the project alone is reinstalled (no deps, no
# network) when a source file changed. Needs root (unshare -m), /usr/bin/python3 with venv
# (Debian: python3-venv) and, for the first build, the package index.
# Knobs: SD_UML_CACHE (the cache of setup-systemd-uml.sh), SD_SYSTEM_PYTHON (/usr/bin/python3).
set -euo pipefail
REPO=$(cd "${1:?usage: systemd-venv.sh REPO}" && pwd)
CACHE=${SD_UML_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ewbd-systemd-uml}
SYSPY=${SD_SYSTEM_PYTHON:-/usr/bin/python3}
die() { echo "systemd-venv: $*" >&2; exit 1; }
[ "$(id -u)" = 0 ] || die "needs root (a private mount namespace puts the venv at /opt/ewbd/venv)"
[ -x "$SYSPY" ] || die "$SYSPY not found"
"$SYSPY" -c 'import ensurepip, venv' 2>/dev/null || die "$SYSPY has no venv/ensurepip (Debian: apt-get install python3-venv)"
V=$CACHE/opt-ewbd; mkdir -p "$V"
exec 8>"$V.lock"; flock 8
deps_key=$( { "$SYSPY" --version; sha256sum "$REPO/pyproject.toml"; } | sha256sum | cut -c1-16)
src_key=$(cd "$REPO" && find ewbd sim_backend firmware_protocol pyproject.toml -type f \
            ! -path '*/__pycache__/*' ! -name '*.pyc' | LC_ALL=C sort | xargs sha256sum | sha256sum | cut -c1-16)
if [ "$(cat "$V/deps.key" 2>/dev/null)" = "$deps_key" ] && [ "$(cat "$V/src.key" 2>/dev/null)" = "$src_key" ] \
   && [ -x "$V/venv/bin/ewbd" ]; then echo "$V/venv"; exit 0; fi
# a copy of the sources: pip builds in the source tree (build/, *.egg-info), which must stay clean
SRC=$(mktemp -d /tmp/ewbd-venv-src.XXXXXX); H=$(mktemp -d /tmp/ewbd-venv-opt.XXXXXX)
trap 'rm -rf "$SRC"; rmdir "$H"' EXIT
(cd "$REPO" && cp -r --parents ewbd sim_backend firmware_protocol pyproject.toml README.md "$SRC/") 2>/dev/null \
  || (cd "$REPO" && cp -r --parents ewbd sim_backend firmware_protocol pyproject.toml "$SRC/")
find "$SRC" -name __pycache__ -prune -exec rm -rf {} +
full=0; [ "$(cat "$V/deps.key" 2>/dev/null)" = "$deps_key" ] && [ -x "$V/venv/bin/python3" ] || full=1
unshare -m --propagation private env SYSPY="$SYSPY" V="$V" SRC="$SRC" H="$H" full=$full bash -euo pipefail -c '
  # this namespace only: a tmpfs over /opt with the host'"'"'s entries bound back (pip may find its
  # wheels there) and the cache at /opt/ewbd; the host'"'"'s /opt is not touched
  mount --bind /opt "$H"
  mount -t tmpfs -o mode=755 tmpfs /opt
  for e in "$H"/* "$H"/.[!.]*; do
    [ -e "$e" ] || continue; n=${e##*/}; [ "$n" = ewbd ] && continue
    if [ -d "$e" ]; then mkdir "/opt/$n"; else : > "/opt/$n"; fi; mount --bind "$e" "/opt/$n"
  done
  mkdir /opt/ewbd && mount --bind "$V" /opt/ewbd
  if [ "$full" = 1 ]; then
    rm -rf /opt/ewbd/venv
    "$SYSPY" -m venv /opt/ewbd/venv
    /opt/ewbd/venv/bin/pip install -q --disable-pip-version-check "$SRC"
    # so that later reinstalls of the project alone need no network (no build isolation)
    /opt/ewbd/venv/bin/pip install -q --disable-pip-version-check "setuptools>=68" wheel
  else
    /opt/ewbd/venv/bin/pip install -q --disable-pip-version-check --no-deps --no-build-isolation --force-reinstall "$SRC"
  fi
  /opt/ewbd/venv/bin/python3 -c "import ewbd, sim_backend, firmware_protocol, can, cantools, mcap"
' >"$V/build.log" 2>&1 || die "venv build failed: $(tail -n 5 "$V/build.log" | tr '\n' ' ')"
echo "$deps_key" > "$V/deps.key"; echo "$src_key" > "$V/src.key"
echo "$V/venv"
