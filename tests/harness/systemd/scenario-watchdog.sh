# Scenario "watchdog" of the systemd harness (tests/test_systemd_watchdog.py): one boot.
# The service runs through the test entry point tests/entry_serve_stall.py (drop-in
# stall-entry.conf); armed at 1.5 kN, its loop stalls on SIGUSR1 while the process lives: the
# pings stop, systemd kills it (watchdog) and restarts it, disarmed. Then every new instance stalls
# by itself after 1 s: the start limit (5 starts in 2 min) leaves the unit failed.
. "$REPO/tests/harness/systemd/lib.sh"
. "$REPO/tests/harness/systemd/install.sh"
mkdir -p /opt/ewbd-test && cp "$REPO/tests/entry_serve_stall.py" /opt/ewbd-test/
mkdir -p /etc/systemd/system/ewbd.service.d && cp "$HARNESS/stall-entry.conf" /etc/systemd/system/ewbd.service.d/
systemctl daemon-reload
# the waits below hold on the reference guest; `scaled` makes them this guest's (lib.sh)
rec start timeout "$(scaled 90)" systemctl enable --now ewbd.service
rec show-start systemctl show ewbd.service -p ActiveState -p MainPID -p NRestarts -p DropInPaths -p ExecStart
rec arm arm_as alice
rec setpoint runuser -u alice -- "$EWBCTL" setpoint 1500
rec force status_until "$(scaled 40)" "state == 'armed' and force_n is not None and abs(force_n - 1500) < 40"
PID1=$(prop ewbd.service MainPID)
rec cursor journalctl -b -n 0 --show-cursor --no-pager
# the process lives and answers on its socket while its tick count stands still: sampled from
# before the stall until the restart
"$PY" "$HARNESS/probe_loop.py" "$PID1" "$OUT/probe" & PROBE=$!
wait_until "$(scaled 20)" bash -c "[ \$(wc -l < '$OUT/probe') -ge 5 ]"   # a few samples of a ticking loop first
rec stall-time bash -c 'date +%s.%N; systemctl kill -s SIGUSR1 --kill-whom=main ewbd.service'
wait_until "$(scaled 60)" bash -c "[ \"\$(systemctl show -p MainPID --value ewbd.service)\" != $PID1 ] && [ \"\$(systemctl show -p ActiveState --value ewbd.service)\" = active ]"
kill $PROBE
rec show-restarted systemctl show ewbd.service -p NRestarts -p MainPID -p ActiveState -p SubState -p Result
rec status-restarted status_until "$(scaled 10)" "True"
rec last-exit cat /var/lib/ewbd/last-exit
rec journal-stall journalctl -b -u ewbd.service -u ewbd-firmware-sim.service -o short-monotonic --no-pager \
  --after-cursor "$(sed -n 's/^-- cursor: //p' "$OUT/cursor")"
copy_logs logs-restart

# --- the start limit: from now on every instance stalls 1 s after it started ticking
mkdir -p /run/ewbd-test && touch /run/ewbd-test/stall-every-start
rec limit-kick systemctl kill -s SIGUSR1 --kill-whom=main ewbd.service
wait_until "$(scaled 150)" bash -c '[ "$(systemctl show -p ActiveState --value ewbd.service)" = failed ]'
rec show-limit systemctl show ewbd.service -p ActiveState -p SubState -p Result -p NRestarts
rec journal-all journalctl -b -u ewbd.service -o short-monotonic --no-pager
