"""The vcan test harness (tests/harness): a real SocketCAN vcan0 where the tests run,
natively or inside a User-Mode-Linux guest. Guest runs are kept short (~0.6 s each,
~2 s with python-can); each test prints what it cost."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time

import pytest

from tests.harness.fixtures import unavailable, vcan_env  # noqa: F401  (fixture)
from tests.harness.vcan import VcanEnvironment, find_vcan, last_reason, probe_vcan


def _timed(venv: VcanEnvironment, what: str, argv, timeout_s, **kw) -> subprocess.CompletedProcess:
    t0 = time.monotonic()
    cp = venv.run(argv, timeout_s=timeout_s, **kw)
    print(f"\n[vcan/{venv.kind}] {what}: one harness run took {time.monotonic() - t0:.3f} s (rc={cp.returncode})")
    return cp


# --------------------------------------------------------------- no guest needed
def test_reason_names_the_failing_step(tmp_path):
    fake = tmp_path / "harness"
    fake.mkdir()
    (fake / "setup-uml.sh").write_text("echo 'setup-uml: boom' >&2; exit 1\n")
    env, reason = probe_vcan("vcan0", mode="uml", harness_dir=fake, cache_dir=tmp_path / "cache")
    assert env is None
    assert reason.startswith("no native vcan (")
    assert reason.endswith("and user-mode kernel setup failed: setup-uml: boom"), reason
    assert find_vcan("vcan0", mode="uml", harness_dir=fake, cache_dir=tmp_path / "cache") is None
    assert last_reason() == reason


def test_unavailable_skips_outside_ci_and_fails_in_ci():
    with pytest.raises(pytest.skip.Exception, match="no vcan: why"):
        unavailable("why", ci=False)
    with pytest.raises(pytest.fail.Exception, match=r"vcan required in CI \(CI=true\): why"):
        unavailable("why", ci=True)


# ------------------------------------------------------------------ with a vcan
def test_one_run_cost(vcan_env):
    cp = _timed(vcan_env, "true", ["true"], timeout_s=10)
    assert cp.returncode == 0


def test_run_returns_streams_status_env_and_cwd(vcan_env, tmp_path):
    script = textwrap.dedent("""\
        echo "out $EWBD_PROBE $(pwd)"
        echo err >&2
        read -r line && echo "stdin not empty: $line"
        cat /sys/class/net/vcan0/type /sys/class/net/vcan0/flags
        exit 3
    """)
    cp = _timed(vcan_env, "status/env/cwd", ["bash", "-c", script], timeout_s=10,
                env={"PATH": "/usr/sbin:/usr/bin:/sbin:/bin", "EWBD_PROBE": "p1"}, cwd=tmp_path)
    assert cp.returncode == 3, cp.stderr
    lines = cp.stdout.splitlines()
    assert lines[0] == f"out p1 {tmp_path}"
    assert cp.stderr.strip() == "err"
    assert "stdin not empty" not in cp.stdout
    assert lines[1] == "280"  # ARPHRD_CAN
    assert int(lines[2], 16) & 0x1  # IFF_UP


def test_timeout_raises_and_leaves_nothing_running(vcan_env, monkeypatch):
    monkeypatch.setenv("EWBD_VCAN_BOOT_ALLOWANCE", "1.5")  # guest boots in ~0.5 s
    t0 = time.monotonic()
    with pytest.raises(subprocess.TimeoutExpired):
        # a marker no other process on a shared machine has
        vcan_env.run(["bash", "-c", "sleep 60.0731 & sleep 60.0731"], timeout_s=1)
    took = time.monotonic() - t0
    print(f"\n[vcan/{vcan_env.kind}] timeout_s=1 run ended after {took:.3f} s")
    assert took < 15
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert "sleep 60.0731" not in ps


def test_candump_records_cansend(vcan_env):
    script = textwrap.dedent("""\
        timeout 10 candump -L -n 1 vcan0,123:7FF & dump=$!
        n=0
        # resend until candump has its frame (it may not have bound yet)
        while kill -0 $dump 2>/dev/null && [ $n -lt 100 ]; do
          sleep 0.05; cansend vcan0 123#DEADBEEF && n=$((n+1))
        done
        wait $dump; rc=$?
        echo "sent $n" >&2
        exit $rc
    """)
    cp = _timed(vcan_env, "candump+cansend", ["bash", "-c", script], timeout_s=15)
    assert cp.returncode == 0, cp.stderr
    line = cp.stdout.strip()
    # e.g. "(1702500000.123456) vcan0 123#DEADBEEF"
    ts, iface, frame = line.split()
    assert iface == "vcan0" and frame == "123#DEADBEEF", line
    assert abs(float(ts.strip("()")) - time.time()) < 120, line


PYCAN_SCRIPT = textwrap.dedent("""\
    import json, socket, struct, sys, time
    import can
    iface = sys.argv[1]
    rx = can.Bus(interface="socketcan", channel=iface,
                 can_filters=[{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}])
    tx = can.Bus(interface="socketcan", channel=iface)
    # the filter as the kernel holds it (SOL_CAN_RAW=101, CAN_RAW_FILTER=1)
    kfilter = rx.socket.getsockopt(101, 1, 64)
    tx.send(can.Message(arbitration_id=0x100, data=b"\\x00", is_extended_id=False))
    t_send = time.time()
    tx.send(can.Message(arbitration_id=0x123, data=bytes([1, 2, 3, 4]), is_extended_id=False))
    time.sleep(0.3)  # the frame waits in the socket: its kernel timestamp stays at arrival
    msg = rx.recv(timeout=5)
    t_recv = time.time()
    extra = rx.recv(timeout=0.2)
    print(json.dumps({
        "id": msg.arbitration_id if msg else None,
        "data": msg.data.hex() if msg else None,
        "ts": msg.timestamp if msg else None,
        "t_send": t_send, "t_recv": t_recv,
        "extra": None if extra is None else extra.arbitration_id,
        "kernel_filtered": rx._is_filtered,
        "kfilter": [list(f) for f in struct.iter_unpack("=II", kfilter)],
    }))
    rx.shutdown(); tx.shutdown()
""")


def test_python_can_socketcan_kernel_timestamps_and_filter(vcan_env):
    # the venv's interpreter by absolute path (no shim)
    cp = _timed(vcan_env, "python-can socketcan", [sys.executable, "-c", PYCAN_SCRIPT, "vcan0"],
                timeout_s=30)
    assert cp.returncode == 0, cp.stderr
    r = json.loads(cp.stdout.strip().splitlines()[-1])
    print(f"[vcan/{vcan_env.kind}] python-can result: {r}")
    assert r["id"] == 0x123 and r["data"] == "01020304"
    assert r["extra"] is None, "frame 0x100 must be dropped by the kernel filter"
    assert r["kernel_filtered"] is True
    # python-can adds CAN_EFF_FLAG to the mask for extended=False (standard ids only)
    assert r["kfilter"] == [[0x123, 0x7FF | 0x80000000]], r["kfilter"]
    # kernel (arrival) timestamp: taken at send time, not when recv() ran 0.3 s later
    assert r["t_send"] - 0.01 <= r["ts"] <= r["t_send"] + 0.2, r
    assert r["t_recv"] - r["ts"] >= 0.25, r
