# The systemd harness: README "Running as a service" -> "Installing on a bench PC", step by step,
# inside the guest as root (sourced by the scenario scripts; $REPO is the checkout, read-only).
# Step 1 (the venv) was built on the host by systemd-venv.sh at the same path and is
# bind-mounted at /opt/ewbd/venv (the guest has no network). Any step here that the README does
# not show is a README defect: keep the two in step.
set -u
cd "$REPO"
# 2. the user; operators in group ewbd (alice), someone outside it (bob)
mkdir -p /etc/sysusers.d && cp systemd/sysusers.d/ewbd.conf /etc/sysusers.d/ && systemd-sysusers
useradd -M -G ewbd alice && useradd -M bob
# 3. the config, then the harness's guest edits, checked: tests/harness/systemd/ewbd-guest.yaml, and
#    the rate, arming gate and CAN timeouts derived from this guest's measured speed
#    (tests/harness/speed.py, on can0 before anything uses it; $OUT/guest-speed.json for the tests,
#    FACTOR for the scenario's waits: lib.sh's `scaled`)
mkdir -p /etc/ewbd && cp docs/ewbd.example.yaml /etc/ewbd/ewbd.yaml
/opt/ewbd/venv/bin/python3 tests/harness/speed.py can0 --systemd-edit "$OUT/guest-speed.yaml" > "$OUT/guest-speed.json" \
  || echo "INSTALL-FAILED: speed probe"
FACTOR=$(/opt/ewbd/venv/bin/python3 -c 'import json, sys; print(json.load(sys.stdin)["factor"])' < "$OUT/guest-speed.json") \
  || FACTOR=1
/opt/ewbd/venv/bin/python3 - /etc/ewbd/ewbd.yaml tests/harness/systemd/ewbd-guest.yaml "$OUT/guest-speed.yaml" <<'PY'
import sys, yaml
def merge(a, b):
    for k, v in b.items():
        a[k] = merge(a.get(k) or {}, v) if isinstance(v, dict) else v
    return a
path, *edits = sys.argv[1:]
cfg = yaml.safe_load(open(path))
for edit in edits:
    cfg = merge(cfg, yaml.safe_load(open(edit)))
open(path, "w").write(yaml.safe_dump(cfg, sort_keys=False))
PY
/opt/ewbd/venv/bin/ewbd design --config /etc/ewbd/ewbd.yaml > "$OUT/design.txt" 2>&1 || echo "INSTALL-FAILED: ewbd design --config"
# 4. the CAN link (the rig's can0 files) and, as on a development PC, vcan0 from systemd-networkd;
#    a .link file applies when the device appears: replay can0's "add" for the one that is there
cp systemd/network/80-can0.* systemd/network/80-vcan0.* /etc/systemd/network/
systemctl enable systemd-networkd 2>/dev/null; systemctl restart systemd-networkd
udevadm control --reload  # udevd caches .link files: load the new one before the replay
udevadm trigger --action=add --settle /sys/class/net/can0
# 5. the units: the firmware simulator first (this PC has no driver board), then ewbd
cp systemd/ewbd.service systemd/ewbd-firmware-sim.service /etc/systemd/system/
systemctl daemon-reload
systemctl enable --now ewbd-firmware-sim.service || echo "INSTALL-FAILED: enable --now ewbd-firmware-sim"
