# Helpers of the systemd harness's scenario scripts (inside the guest, as root; $OUT is the
# results directory on the host, read by the tests after the guest powered off).
EWBCTL=/opt/ewbd/venv/bin/ewbctl
PY=/opt/ewbd/venv/bin/python3
HARNESS=$REPO/tests/harness/systemd
# scaled S: S seconds (what holds on the reference guest) for this guest, whole seconds rounded up:
# FACTOR is its measured slowness (install.sh, tests/harness/speed.py; 1 until measured)
scaled() { awk -v s="$1" -v f="${FACTOR:-1}" 'BEGIN { v = s * f; printf "%d\n", (v == int(v)) ? v : int(v) + 1 }'; }
# rec NAME CMD...: CMD's stdout+stderr into $OUT/NAME, its exit status into $OUT/NAME.rc
rec() { local n=$1; shift; "$@" > "$OUT/$n" 2>&1; local rc=$?; echo "$rc" > "$OUT/$n.rc"; return $rc; }
# wait_until TIMEOUT_S CMD...: poll CMD every 0.2 s until it succeeds; 1 when the time ran out
wait_until() {
  local end=$(( $(date +%s%N) + ${1%.*} * 1000000000 )); shift
  until "$@" >/dev/null 2>&1; do [ "$(date +%s%N)" -lt "$end" ] || return 1; sleep 0.2; done
}
prop() { systemctl show -p "$2" --value "$1"; }
is_state() { [ "$(prop "$1" ActiveState)" = "$2" ]; }
# arm_as USER: `ewbctl arm` as an operator; refusals that a starting service gives for a moment
# (the loop not on time yet, the first telemetry or heartbeat not in) are retried for 60 s (scaled)
arm_as() {
  local out rc end=$(( $(date +%s) + $(scaled 60) ))
  while :; do
    out=$(runuser -u "$1" -- "$EWBCTL" arm 2>&1); rc=$?
    echo "$out"
    [ $rc = 0 ] && return 0
    [ $rc = 1 ] && echo "$out" | grep -qiE 'on time|no telemetry|telemetry is|heartbeat' && [ "$(date +%s)" -lt $end ] || return $rc
    sleep 0.5
  done
}
# status_until TIMEOUT_S EXPR: the daemon's status (as root, through the socket) until EXPR holds
status_until() { "$PY" "$HARNESS/poll_status.py" "$@"; }
# copy_logs DIR: the MCAP files of /var/log/ewbd into $OUT/DIR, and control.json: each file as
# the installed ewbd reads it (last_control.py)
copy_logs() {
  mkdir -p "$OUT/$1"; cp -p /var/log/ewbd/*.mcap "$OUT/$1/" 2>/dev/null; ls -l --time-style=+%s /var/log/ewbd > "$OUT/$1/ls.txt" 2>&1
  "$PY" "$HARNESS/last_control.py" /var/log/ewbd/ewbd-2*.mcap > "$OUT/$1/control.json" 2> "$OUT/$1/control.err"
}
