"""``kill -9`` of the daemon mid-run (native, model backend, real time): the MCAP log keeps
every tick up to at most 1 s before the kill.

The daemon ``python -m ewbd run --duration 60 --log X.mcap`` runs in its own session; once
its log has a few seconds of data the test records the wall time and SIGKILLs the daemon
process only. Its MCAP writer (``ewbd.mcaplog._proc``, a separate process) may then see EOF
on its doorbell pipe and finalize the file, or the file may end in a truncated tail: both
are accepted. The file is read with mcap's stream reader up to the tail (and with
``ewbd.mcaplog.reader.read_log``, which tolerates it); asserted:

* /ewb/loop ``tick`` is 0, 1, 2, ... n-1 without a gap, and /ewb/telemetry and
  /ewb/control carry the same n ticks (the writer writes a tick's topics together);
* log_time (ns since the Unix epoch) is strictly increasing at the loop period, and the
  newest tick's log_time is at most 1 s before the kill (and not after it);
* the writer process does not outlive the daemon for long (it finalizes or exits).

Killing the writer too (the whole process group) and the writer's own death are covered at
the logger level in tests/test_mcaplog.py (test_sigkill_everything_leaves_readable_prefix,
test_parent_death_finalizes_file); not repeated here.
"""
from __future__ import annotations

import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from mcap.records import Channel, Footer, Message
from mcap.stream_reader import StreamReader

from ewbd.mcaplog.reader import read_log

ROOT = Path(__file__).resolve().parents[1]
MAX_LOSS_S = 1.0


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def _stream(path: Path):
    """(ticks of /ewb/loop, their log_time, per-topic message counts, footer seen, error at the tail)."""
    channels: dict[int, str] = {}
    ticks, times, counts = [], [], {}
    footer, err = False, None
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id, "?")
                    counts[topic] = counts.get(topic, 0) + 1
                    if topic == "/ewb/loop":
                        ticks.append(struct.unpack_from("<q", rec.data, 4)[0])  # CDR: the header, then tick
                        times.append(rec.log_time)
                elif isinstance(rec, Footer):
                    footer = True
        except Exception as e:  # noqa: BLE001  the truncated tail
            err = f"{type(e).__name__}: {e}"
    return ticks, times, counts, footer, err


def _ticks_logged(path: Path) -> int:
    if not path.exists() or path.stat().st_size < 1000:
        return 0
    return len(_stream(path)[0])


def test_kill9_daemon_keeps_the_log_up_to_one_second_before(tmp_path):
    log = tmp_path / "X.mcap"
    err = open(tmp_path / "daemon.err", "w")
    proc = subprocess.Popen([sys.executable, "-m", "ewbd", "run", "--duration", "60", "--profile", "step:2000",
                             "--log", str(log)],
                            cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                            start_new_session=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    pgid = proc.pid
    try:
        deadline = time.monotonic() + 60
        while _ticks_logged(log) == 0:
            assert proc.poll() is None, (proc.returncode, (tmp_path / "daemon.err").read_text())
            assert time.monotonic() < deadline, "no data in the log within 60 s"
            time.sleep(0.2)
        time.sleep(3.0)  # a few seconds of run
        assert proc.poll() is None, (tmp_path / "daemon.err").read_text()
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert proc.returncode == -signal.SIGKILL
        # the writer sees EOF on its doorbell pipe: it finalizes (or dies); it must not linger
        t0 = time.monotonic()
        while _group_alive(pgid) and time.monotonic() - t0 < 20:
            time.sleep(0.05)
        writer_exit_s = time.monotonic() - t0
        lingering = _group_alive(pgid)
    finally:
        if _group_alive(pgid):
            os.killpg(pgid, signal.SIGKILL)
        err.close()

    ticks, times, counts, footer, tail_err = _stream(log)
    d = read_log(log)
    n = len(ticks)
    t = np.array(times, dtype=np.int64)
    loss_s = (kill_ns - int(t[-1])) * 1e-9 if n else float("inf")
    span_s = (t[-1] - t[0]) * 1e-9 if n else 0.0
    print(f"\n[kill9] {n} ticks logged over {span_s:.2f} s of loop time (last tick {ticks[-1] if n else None}); "
          f"file {'finalized (footer)' if footer else f'truncated ({tail_err})'}, {log.stat().st_size} bytes; "
          f"newest tick {loss_s * 1e3:.1f} ms before the kill; writer gone {writer_exit_s:.2f} s after the kill; "
          f"topics {counts}")
    assert not lingering, "the MCAP writer process outlived the killed daemon by 20 s"
    assert n > 0
    # continuity. ``tick`` is the loop's deadline index: an overrun skips periods (not caught up),
    # so a gap in it is legitimate exactly where the loop reported one: the cumulative ``overruns``
    # of the next tick is one more, and /ewb/events has "tick k overran: skipped m period(s)".
    k = np.array(ticks, dtype=np.int64)
    assert k[0] == 0
    step = np.diff(k)
    assert (step >= 1).all(), "ticks out of order or repeated"
    ovr = d["/ewb/loop"]["overruns"]
    np.testing.assert_array_equal(np.diff(ovr), (step > 1).astype(np.int64))
    reported = {}
    for e in d.events:
        m = re.fullmatch(r"tick (\d+) overran: skipped (\d+) period\(s\)", e.message)
        if e.name == "overrun" and m:
            reported[int(m.group(1))] = int(m.group(2))
    gaps = {int(k[i]): int(step[i] - 1) for i in np.flatnonzero(step > 1)}
    assert all(reported.get(kk) == m for kk, m in gaps.items()), \
        {kk: (m, reported.get(kk)) for kk, m in gaps.items() if reported.get(kk) != m}
    # log_time (ns since the epoch) = start + tick * period: the deadlines themselves
    cfg = yaml.safe_load(d.metadata["config"]["yaml"])
    period_ns = 1e9 / float(cfg["loop"]["rate_hz"])
    assert np.all(np.abs((t - t[0]) - k * period_ns) < 1000), "log_time is not start + tick * period"
    # the bound
    assert loss_s <= MAX_LOSS_S, loss_s
    assert int(t[-1]) <= kill_ns + 5_000_000, (t[-1] - kill_ns) / 1e6
    # every topic of a tick together; read_log agrees with the stream reader
    for topic in ("/ewb/telemetry", "/ewb/control", "/ewb/plant"):
        if topic in counts:
            assert counts[topic] == n, (topic, counts)
    assert len(d["/ewb/loop"]) == n
    np.testing.assert_array_equal(d["/ewb/loop"]["tick"], k)
    assert d.truncated == (not footer)
    # the run was in progress: the step was being driven (model backend)
    assert np.nanmax(d["/ewb/telemetry"]["force_n"]) > 1000.0
