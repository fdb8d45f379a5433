#!/bin/bash
# with-vcan.sh CMD [ARGS...]
# ewbd test harness. Runs CMD (as root, same cwd, same environment, same filesystem)
# inside a User-Mode-Linux kernel in which vcan0 (or $VCAN_IFACES, comma/space
# separated) is up, for hosts whose kernel has no CAN. CMD's stdout/stderr stream
# back; the exit status is CMD's (125 = wrapper/guest failure, 124 = $VCAN_TIMEOUT
# seconds hit). CMD's stdin is /dev/null. Every call boots a fresh guest (~0.6 s).
#
# Adapted from the measured recipe in shared/vcan-uml/with-vcan.sh; changes: the
# cache is ${XDG_CACHE_HOME:-$HOME/.cache}/ewbd-vcan-uml, scripts are invoked via
# bash and the init is copied into the run dir, so the checkout's exec bits don't matter.
#
# Knobs: VCAN_TIMEOUT, VCAN_IFACES, VCAN_UML_MEM (1G), VCAN_RMEM (4194304), VCAN_NICE (-10 as root),
#        VCAN_EXTRA_MODS ("drivers/net/can/vxcan,net/can/can-gw"), VCAN_UML_SECCOMP (auto),
#        VCAN_TIMING=1 (print phase timings to stderr), VCAN_KEEP=1 (keep run dir),
#        VCAN_UML_CACHE, VCAN_UML_SUITE, VCAN_UML_MIRROR (see setup-uml.sh).
# Facts: the guest has one CPU and every system call costs ~30-75 us (a closed loop
# of two processes over vcan holds ~200 Hz): test function and protocol here, measure
# timing natively. Socket receive buffers are raised to VCAN_RMEM (4 MiB) because a
# burst sender on one CPU outruns a receiver at the default 212 KB. python3 starts in
# ~0.3 s inside, `import can` takes ~1 s: call the venv's interpreter directly.
set -uo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CACHE=${VCAN_UML_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/ewbd-vcan-uml}
[ $# -gt 0 ] || { echo "usage: $0 CMD [ARGS...]" >&2; exit 125; }
VCAN_UML_CACHE=$CACHE bash "$HERE/setup-uml.sh" || exit 125
INTERP=$(cat "$CACHE/interp")
# re-point the short ld.so symlink atomically (concurrent runs may be exec'ing it)
[ "$INTERP" = "$CACHE/ld.so" ] || [ "$(readlink "$INTERP" 2>/dev/null)" = "$CACHE/ld.so" ] \
  || { ln -sfn "$CACHE/ld.so" "$INTERP.$$" && mv -Tf "$INTERP.$$" "$INTERP"; } || exit 125

RUN=$(mktemp -d /tmp/vcan-run.XXXXXX)
trap '[ -n "${VCAN_KEEP:-}" ] || rm -rf "$RUN"' EXIT
cp "$HERE/uml-init.sh" "$RUN/init"; chmod 755 "$RUN/init"
printf '%s\0' "$@" > "$RUN/argv0"
env -0 > "$RUN/env0"
printf '%s' "$PWD" > "$RUN/cwd"
ifs=${VCAN_IFACES:-vcan0}; ifs=${ifs// /,}
mods=${VCAN_EXTRA_MODS:-}; mods=${mods// /,}

# The guest's serial lines write into pipes drained by cat, so UML never
# touches (e.g. sets O_NONBLOCK on) the caller's own stdout/stderr.
exec 3> >(exec cat); outpid=$!
exec 4> >(exec cat >&2); errpid=$!
T=()
[ -n "${VCAN_TIMEOUT:-}" ] && T=(timeout -k 10 "$VCAN_TIMEOUT")
# The guest runs a closed loop of 3-5 processes on ONE host CPU: with the host loaded (load 11 on
# 2 cores measured here) it was descheduled for 0.3-1.4 s at a time, past every timeout of the
# runs. VCAN_NICE (default -10 as root, as SD_NICE in with-systemd.sh; 0 = off) gives it the CPU.
NICE=${VCAN_NICE--10}; [ "$(id -u)" = 0 ] || NICE=0
date +%s.%N > "$RUN/t_start"
"${T[@]}" nice -n "$NICE" env LD_LIBRARY_PATH="$CACHE/lib" "$CACHE/linux.uml" \
  umid="vcan$$" uml_dir="$RUN" mem="${VCAN_UML_MEM:-1G}" \
  root=/dev/root rootfstype=hostfs rootflags=/ rw quiet \
  initcall_blacklist=raid6_init,raid6_select_algo \
  seccomp="${VCAN_UML_SECCOMP:-auto}" \
  init="$RUN/init" vcanrun="$RUN" vcanmods="$CACHE/modules" \
  vcanifs="$ifs" vcanrmem="${VCAN_RMEM:-4194304}" ${mods:+vcanextramods="$mods"} \
  con=null con0=null,fd:5 ssl=null ssl0=null,fd:3 ssl1=null,fd:4 \
  </dev/null >"$RUN/uml.log" 2>&1 5>"$RUN/console.log" &
upid=$!
sig=
trap 'sig=143; kill -TERM $upid 2>/dev/null' TERM HUP
trap 'sig=130; kill -TERM $upid 2>/dev/null' INT
wait $upid; urc=$?
while kill -0 $upid 2>/dev/null; do wait $upid; urc=$?; done
date +%s.%N > "$RUN/t_end"
exec 3>&- 4>&-
# wait for both drains, so that no output is lost when this script exits
while kill -0 $outpid 2>/dev/null || kill -0 $errpid 2>/dev/null; do sleep 0.01; done
if [ -n "${VCAN_TIMING:-}" ]; then
  awk -v s="$(cat "$RUN/t_start")" -v r="$(cat "$RUN/t_ready" 2>/dev/null || echo 0)" \
      -v d="$(cat "$RUN/t_done" 2>/dev/null || echo 0)" -v e="$(cat "$RUN/t_end")" \
      'BEGIN{printf "with-vcan: boot->cmd %.3fs, cmd %.3fs, shutdown %.3fs, total %.3fs\n", r-s, d-r, e-d, e-s}' >&2
fi
if [ -s "$RUN/rc" ]; then exit "$(cat "$RUN/rc")"; fi
echo "with-vcan: guest ended without a result (uml rc=$urc); logs:" >&2
tail -n 30 "$RUN/uml.log" "$RUN/console.log" >&2
[ "$urc" = 124 ] && exit 124
exit "${sig:-125}"
