"""`ewbctl gains FILE.yaml` on a running `ewbd serve`: a whole controller section applied
between ticks without a bump, logged exactly (event and the next file's metadata); an
invalid file refused with a clear error and the loop untouched."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import yaml

from ewbd.mcaplog.reader import read_log
from ewbd.service.ewbctl import main as ewbctl_main
from tests.test_serve import _start, _stop, arm, call

ROOT = Path(__file__).resolve().parents[1]
TUNED = ROOT / "docs" / "tuning" / "robust-mu-0.35-0.45.yaml"  # what `ewbd tune --write` wrote


def _settle(sock, force_n, within_s=15.0):
    end = time.monotonic() + within_s
    while time.monotonic() < end:
        st = call(sock, cmd="status")
        if abs(st["force_n"] - force_n) < 0.005 * force_n:
            return st
        time.sleep(0.1)
    raise AssertionError(f"force did not settle at {force_n} N: {st}")


def test_gains_apply_bumplessly_and_are_logged(tmp_path):
    tuned = yaml.safe_load(TUNED.read_text())["controller"]
    proc, listener, sock = _start(tmp_path)
    try:
        assert arm(sock)["ok"]
        assert call(sock, cmd="setpoint", value=3000.0)["ok"]
        _settle(sock, 3000.0)
        time.sleep(1.0)
        assert ewbctl_main(["--socket", sock, "gains", str(TUNED)]) == 0
        time.sleep(1.0)
        st = call(sock, cmd="status")
        assert st["state"] == "armed" and abs(st["force_n"] - 3000.0) < 0.01 * 3000.0, st
        old = st["log_file"]
        assert call(sock, cmd="log_rotate")["ok"]
        end = time.monotonic() + 10
        while call(sock, cmd="status")["log_file"] == old and time.monotonic() < end:
            time.sleep(0.1)
        new = call(sock, cmd="status")["log_file"]
        assert new != old
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    first = read_log(old)
    [ev] = [e for e in first.events if e.name == "gains"]
    for key, value in tuned.items():  # exactly: repr of the float, the choice as is
        assert f"controller.{key} = {value!r}" in ev.message, (key, ev.message)
    # no bump: the command's tick-to-tick change at the switch is no larger than the loop's
    # own tick-to-tick changes in the held state, under the old gains and the new (plus 1 mV)
    ctl = first["/ewb/control"]
    t, u = ctl.log_time, ctl["voltage_cmd_v"]
    k = int(np.searchsorted(t, ev.log_time_ns))
    du = np.abs(np.diff(u))
    own = np.concatenate([du[k - 500:k - 2], du[k + 3:k + 500]])
    assert own.size > 800
    assert du[k - 2:k + 3].max() <= own.max() + 1e-3, (du[k - 2:k + 3], own.max())
    # the next file's metadata holds the effective values, exactly
    cfg = yaml.safe_load(read_log(new).metadata["config"]["yaml"])["controller"]
    assert {k_: cfg[k_] for k_ in tuned} == tuned


def test_an_invalid_gains_file_is_refused_and_changes_nothing(tmp_path, capsys):
    bad = {
        "unknown.yaml": ("controller:\n  kq: 1.0\n", 1, "unknown controller key 'kq'"),
        "bounds.yaml": ("controller:\n  ki: 0.5\n", 1, "outside"),
        "schema.yaml": ("controller:\n  output_min_v: 0.0\n  output_max_v: 0.0\n", 1, "output_min_v must be below"),
        "choice.yaml": ("controller:\n  anti_windup: sometimes\n", 1, "anti_windup"),
        "nosection.yaml": ("plant:\n  mu: 0.4\n", 2, "no controller: section"),
        "dup.yaml": ("controller:\n  kp: 1.0e-4\n  kp: 2.0e-4\n", 2, "duplicate key"),
    }
    for name, (text, _, _) in bad.items():
        (tmp_path / name).write_text(text)
    proc, listener, sock = _start(tmp_path)
    try:
        assert arm(sock)["ok"]
        assert call(sock, cmd="setpoint", value=2000.0)["ok"]
        _settle(sock, 2000.0)
        before = call(sock, cmd="status")
        capsys.readouterr()
        for name, (_, rc, fragment) in bad.items():
            assert ewbctl_main(["--socket", sock, "gains", str(tmp_path / name)]) == rc, name
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1 and fragment in err, (name, err)
        assert ewbctl_main(["--socket", sock, "gains", str(tmp_path / "absent.yaml")]) == 2
        after = call(sock, cmd="status")
        # untouched: still armed, holding (a host stall on a shared machine may nudge the force)
        assert after["state"] == "armed" and abs(after["force_n"] - 2000.0) < 0.05 * 2000.0, after
        assert abs(after["i_term_v"] - before["i_term_v"]) < 0.05 * abs(before["i_term_v"]) + 1e-3
        log = after["log_file"]
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    assert not [e for e in read_log(log).events if e.name == "gains"]
