# Scenario "service" of the systemd harness (tests/test_systemd_service.py): one boot.
# install per README; start (states seen while starting); status, socket, operators; arm and a
# setpoint over can0; log rotation and retention; security online vs offline; networkd; stop
# (the bus during it); then can0 removed (BindsTo=), brought back, started again.
. "$REPO/tests/harness/systemd/lib.sh"
. "$REPO/tests/harness/systemd/install.sh"
# the waits below hold on the reference guest; `scaled` makes them this guest's (lib.sh)
START_S=$(scaled 90)

# --- start: `enable --now` returns once READY=1 arrived; ActiveState polled meanwhile
( while :; do echo "$(date +%s.%N) $(prop ewbd.service ActiveState)"; sleep 0.05; done ) > "$OUT/states-during-start" & POLL=$!
rec start-time bash -c 'T0=$(date +%s.%N); timeout '"$START_S"' systemctl enable --now ewbd.service; rc=$?; echo "$T0 $(date +%s.%N) rc=$rc"; exit $rc'
kill $POLL; wait $POLL 2>/dev/null
# when systemd entered "active", to the microsecond (realtime, the clock of the MCAP's log times)
rec active-enter systemctl show ewbd.service -p ActiveEnterTimestamp --timestamp=us+utc
rec show-after-start systemctl show ewbd.service -p ActiveState -p SubState -p Type -p NotifyAccess -p StatusText \
  -p MainPID -p ExecMainStartTimestampMonotonic -p ActiveEnterTimestampMonotonic -p WatchdogUSec -p User -p Group \
  -p NRestarts -p TimeoutStopUSec -p UnitFileState -p BindsTo
rec status-after-start systemctl status ewbd.service --no-pager -l -n 0
rec sock stat -c '%A %U %G' /run/ewbd/control.sock
# the real-time settings in the sandbox (CAP_SYS_NICE, CAP_IPC_LOCK): the loop thread's class,
# priority and CPU, and the locked memory
MAIN=$(prop ewbd.service MainPID)
rec threads ps -L -o tid=,cls=,rtprio=,psr=,comm= -p "$MAIN"
rec vmlck grep VmLck "/proc/$MAIN/status"
rec fwsim-show systemctl show ewbd-firmware-sim.service -p ActiveState -p SubState -p DynamicUser -p MainPID

# --- operators: alice (group ewbd) and bob (not)
rec ewbctl-alice runuser -u alice -- "$EWBCTL" status
rec ewbctl-bob runuser -u bob -- "$EWBCTL" status

# --- log rotation and retention in the sandbox: an "old" log (40 days) must go on rotation.
#     Disarmed: starting the new writer process takes the guest's one CPU for ~1 s, which starves the
#     firmware-sim past the 0.25 s telemetry timeout (a telemetry_stale fault when armed).
OLD=/var/log/ewbd/ewbd-20200101T000000.000000Z.mcap
runuser -u ewbd -- sh -c "head -c 4096 /dev/zero > $OLD && touch -d '40 days ago' $OLD"
rec logs-before-rotate ls -l --time-style=+%s /var/log/ewbd
rec rotate runuser -u alice -- "$EWBCTL" log rotate
wait_until "$(scaled 30)" bash -c "[ ! -e $OLD ] && [ \$(ls /var/log/ewbd/ewbd-2*.mcap | wc -l) -ge 2 ]"
rec logs-after-rotate ls -l --time-style=+%s /var/log/ewbd

# --- security: the running unit vs the offline check of the same file
rec security-online systemd-analyze security ewbd.service --no-pager
rec security-offline systemd-analyze security --offline=yes --no-pager /etc/systemd/system/ewbd.service

# --- systemd-networkd: vcan0 from 80-vcan0.netdev/.network, can0 matched by the rig's files
wait_until "$(scaled 20)" bash -c "networkctl status vcan0 --no-pager | grep -q 'State: .*configured'"
rec networkctl-list networkctl list --no-pager
rec networkctl-vcan0 networkctl status vcan0 --no-pager
rec iplink-vcan0 ip -d link show vcan0
rec networkctl-can0 networkctl status can0 --no-pager
rec iplink-can0 ip -d link show can0
rec verify systemd-analyze verify /etc/systemd/system/ewbd.service /etc/systemd/system/ewbd-firmware-sim.service

# --- arm, then a setpoint (issue 9: a setpoint is refused while disarmed; after arm it is 0 N).
#     Armed only briefly before the stop: a loaded host deschedules the whole guest for up to
#     ~0.5 s, and a stall that long while armed is (rightly) a fault.
rec arm arm_as alice
rec setpoint runuser -u alice -- "$EWBCTL" setpoint 2000
rec force status_until "$(scaled 40)" "state == 'armed' and force_n is not None and abs(force_n - 2000) < 40"
wait_until "$(scaled 10)" bash -c "systemctl status ewbd.service --no-pager -n 0 | grep -q 'armed; .*setpoint 2000 N'"
rec status-armed systemctl status ewbd.service --no-pager -l -n 0

# --- stop while armed at 2 kN: the bus during it, the time it takes, how it ended
candump -L can0,100:7FF > "$OUT/stop-bus.log" 2>/dev/null & CD=$!
sleep 0.5
rec stop-time bash -c 'T0=$(date +%s.%N); systemctl stop ewbd.service; rc=$?; echo "$T0 $(date +%s.%N) rc=$rc"'
sleep 0.5; kill $CD; wait $CD 2>/dev/null
rec show-after-stop systemctl show ewbd.service -p ActiveState -p SubState -p Result -p ExecMainCode -p ExecMainStatus -p NRestarts
rec last-exit cat /var/lib/ewbd/last-exit
rec journal-first journalctl -b -u ewbd.service -o short-monotonic --no-pager
copy_logs logs-stop

# --- can0 removed under a running, armed service: BindsTo= stops it (and the firmware-sim)
rec restart-for-del timeout "$START_S" systemctl start ewbd.service
rec arm-for-del arm_as alice
rec setpoint-for-del runuser -u alice -- "$EWBCTL" setpoint 1000
rec force-for-del status_until "$(scaled 40)" "state == 'armed' and force_n is not None and abs(force_n - 1000) < 30"
rec cursor-del journalctl -b -n 0 --show-cursor --no-pager
rec del-time bash -c 'T0=$(date +%s.%N); ip link del can0; echo "$T0"'
wait_until "$(scaled 30)" bash -c "[ \"\$(systemctl show -p ActiveState --value ewbd.service)\" != active ] && [ \"\$(systemctl show -p ActiveState --value ewbd.service)\" != deactivating ]"
rec show-after-del systemctl show ewbd.service -p ActiveState -p SubState -p Result -p ExecMainCode -p ExecMainStatus
rec fwsim-after-del systemctl show ewbd-firmware-sim.service -p ActiveState -p SubState
rec journal-del journalctl -b -u ewbd.service -u ewbd-firmware-sim.service -u sys-subsystem-net-devices-can0.device -o short-monotonic --no-pager --after-cursor "$(sed -n 's/^-- cursor: //p' "$OUT/cursor-del")"
copy_logs logs-del

# --- can0 back: start both again, arm
ip link add dev can0 type vcan && ip link set can0 up
wait_until "$(scaled 20)" systemctl is-active --quiet sys-subsystem-net-devices-can0.device
rec start-after-readd timeout "$START_S" systemctl start ewbd-firmware-sim.service ewbd.service
rec arm-after-readd arm_as alice
rec show-after-readd systemctl show ewbd.service -p ActiveState -p SubState -p NRestarts
rec status-after-readd "$EWBCTL" --json status
systemctl stop ewbd.service
