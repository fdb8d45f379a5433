# Scenario "live-control" of the systemd harness (tests/test_live_control_systemd.py): one boot.
# Installed per README, then the live view with control (service.live_view, live_control safe) and
# the unit's live-view drop-in (systemd/ewbd-live-view.conf: AF_INET, loopback only). Armed at
# 1.5 kN by alice (group ewbd) over the control socket; then bob, outside the group (no control
# socket for him), presses E-stop in Foxglove (tests/js/console_client.mjs, @foxglove/ws-protocol's
# FoxgloveClient) on ws://127.0.0.1:8765: the brake stops (PC_EStop on can0, force to 0).
. "$REPO/tests/harness/systemd/lib.sh"
. "$REPO/tests/harness/systemd/install.sh"
"$PY" - /etc/ewbd/ewbd.yaml <<'PY'
import sys, yaml
path = sys.argv[1]
cfg = yaml.safe_load(open(path))
cfg["service"].update(live_view=True, live_host="127.0.0.1", live_port=8765, live_control="safe")
open(path, "w").write(yaml.safe_dump(cfg, sort_keys=False))
PY
mkdir -p /etc/systemd/system/ewbd.service.d
cp systemd/ewbd-live-view.conf /etc/systemd/system/ewbd.service.d/live-view.conf
systemctl daemon-reload
rec start timeout "$(scaled 90)" systemctl enable --now ewbd.service
rec show-start systemctl show ewbd.service -p ActiveState -p MainPID -p DropInPaths -p RestrictAddressFamilies \
  -p IPAddressAllow -p IPAddressDeny
rec arm arm_as alice
rec setpoint runuser -u alice -- "$EWBCTL" setpoint 1500
rec force status_until "$(scaled 40)" "state == 'armed' and force_n is not None and abs(force_n - 1500) < 40"
rec ewbctl-bob runuser -u bob -- "$EWBCTL" estop
candump -L can0,010:7FF,100:7FF > "$OUT/estop-bus.log" 2>/dev/null & CD=$!
sleep 0.5
rec estop-time date +%s.%N
rec foxglove-estop runuser -u bob -- timeout "$(scaled 60)" node "$REPO/tests/js/console_client.mjs" \
  ws://127.0.0.1:8765 <<< '{"op":"call","service":"ewb/estop","timeout_s":30}'
rec stopped status_until "$(scaled 20)" "state == 'fault' and force_n is not None and force_n < 100"
sleep 0.5; kill $CD; wait $CD 2>/dev/null
rec journal journalctl -b -u ewbd.service -o short-monotonic --no-pager
rec stop timeout "$(scaled 30)" systemctl stop ewbd.service
copy_logs logs
