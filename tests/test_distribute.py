"""ewbd.tools.distribute.map_chunks: the result is the same, bit for bit, in-process, on a process
pool and on Dask, however the samples are chunked; a Dask worker killed mid-chunk changes nothing
(the scheduler runs its chunk again); dask missing, a bad or unreachable scheduler address and a
scheduler lost mid-sweep each end in one line with its exit status, and dask writes nothing of its
own to stderr; a chunk's own exception reaches the caller, a chunk that kills every worker that
runs it ends in one line; Ctrl-C closes the cluster (no worker process outlives it).

The chunk functions (tests/distribute_chunks.py) do real numpy work seeded per sample index, so
"the same bits" is a claim about the computation, not about a constant.
"""
from __future__ import annotations

import functools
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ewbd.errors import ConfigError, EwbdError
from ewbd.tools.distribute import map_chunks, sample_chunks
from tests.distribute_chunks import dying_chunk, failing_chunk, marked_chunk, sample_stats, stats_chunk

ROOT = Path(__file__).resolve().parents[1]
SEED = 2026
N = 30
WAIT_S = 240.0  # an overall bound for anything that waits on worker processes (a slow, busy machine)


@pytest.fixture(scope="module")
def reference() -> np.ndarray:
    """The samples computed one by one, here, without map_chunks or stats_chunk."""
    return np.array([sample_stats(i, SEED) for i in range(N)])


def _bits(results: list) -> bytes:
    return np.concatenate(results).tobytes()


@pytest.mark.parametrize("workers, chunk_size", [(1, N), (1, 7), (2, 7), (2, 1)])
def test_in_process_and_pool_same_bits(reference, workers, chunk_size):
    chunks = sample_chunks(N, chunk_size)
    out = map_chunks(functools.partial(stats_chunk, seed=SEED), chunks, workers=workers)
    assert [len(r) for r in out] == [b - a for a, b in chunks]  # in the order of chunks
    assert _bits(out) == reference.tobytes()


def test_dask_local_same_bits_and_only_the_bar_on_stderr(reference, capfd):
    chunks = sample_chunks(N, 4)
    out = map_chunks(functools.partial(stats_chunk, seed=SEED), chunks, workers=2, dask="local",
                     progress=True, desc="mc")
    assert [len(r) for r in out] == [b - a for a, b in chunks]
    assert _bits(out) == reference.tobytes()
    captured = capfd.readouterr()
    assert captured.out == ""
    assert f"0/{len(chunks)}" in captured.err  # the bar, drawn over the chunks (it redraws at most 10/s)
    lines = [ln for ln in captured.err.replace("\r", "\n").splitlines() if ln.strip()]
    assert lines and all(ln.startswith("mc:") for ln in lines), captured.err


@pytest.mark.parametrize("workers, dask", [(1, None), (2, None), (2, "local")])
def test_a_chunks_own_error_is_raised(workers, dask, capfd):
    with pytest.raises(ValueError, match="chunk 4 failed"):
        map_chunks(functools.partial(failing_chunk, bad_start=4), sample_chunks(8, 2), workers=workers, dask=dask)
    assert capfd.readouterr().err == ""  # dask's workers log the failure; not on our stderr


def test_a_chunk_that_kills_its_worker_every_time_one_line_exit_3(capfd):
    """Dask runs it again on a new worker (distributed.scheduler.allowed-failures, 3 by default), then
    gives up: one line, exit 3."""
    with pytest.raises(EwbdError) as ei:
        map_chunks(functools.partial(dying_chunk, bad_start=2), sample_chunks(6, 2), workers=1, dask="local")
    assert ei.value.exit_code == 3 and "\n" not in str(ei.value) and "every worker that ran it died" in str(ei.value)
    assert capfd.readouterr().err == ""


def _marks(marks: Path, kind: str) -> dict[int, set[int]]:
    """chunk start -> pids that left a `kind` (start/done) mark for it."""
    out: dict[int, set[int]] = {}
    for p in marks.iterdir():
        k, start, pid = p.name.split("-")
        if k == kind:
            out.setdefault(int(start), set()).add(int(pid))
    return out


def _wait_for(cond, what: str):
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.02)
    raise AssertionError(f"waited {WAIT_S:g} s for {what}")


def _in_flight(marks: Path, fresh_s: float) -> tuple[int, int] | None:
    """A (chunk start, pid) that started less than fresh_s ago and is not done."""
    done = _marks(marks, "done")
    for p in marks.glob("start-*"):
        _, start, pid = p.name.split("-")
        text = p.read_text()
        if text and int(pid) not in done.get(int(start), ()) and time.time() - float(text) < fresh_s:
            return int(start), int(pid)
    return None


def _in_thread(fn, *args, **kwargs) -> tuple[threading.Thread, dict]:
    box: dict = {}

    def run():
        try:
            box["result"] = fn(*args, **kwargs)
        except BaseException as exc:  # noqa: BLE001 -- handed to the test's thread
            box["error"] = exc
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, box


def test_dask_worker_killed_mid_chunk_changes_nothing(reference, tmp_path):
    """A scheduler of our own (LocalCluster here) reached by its address: map_chunks' tcp:// path."""
    from distributed import LocalCluster
    sleep_s = 1.5
    fn = functools.partial(marked_chunk, seed=SEED, marks=str(tmp_path), sleep_s=sleep_s)
    chunks = sample_chunks(N, 5)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        t, box = _in_thread(map_chunks, fn, chunks, workers=2, dask=cluster.scheduler_address)
        _wait_for(lambda: _marks(tmp_path, "done"), "the first chunk done")
        start, pid = _wait_for(lambda: _in_flight(tmp_path, sleep_s / 2), "a chunk just started")
        assert pid != os.getpid()  # a worker process, not us
        os.kill(pid, signal.SIGKILL)
        t.join(WAIT_S)
        assert not t.is_alive(), "map_chunks did not finish"
    assert "error" not in box, box.get("error")
    assert _bits(box["result"]) == reference.tobytes()
    done = _marks(tmp_path, "done")
    assert pid not in done.get(start, set())
    assert done[start] - {pid}  # the chunk the killed worker was running ran again elsewhere
    assert set(done) == {a for a, _ in chunks}


def test_ctrl_c_closes_the_cluster_quietly(tmp_path):
    """SIGINT to a process running a Dask sweep: it exits 130 with nothing on stderr, and every worker
    process that ran a chunk is gone."""
    code = ("import functools, sys\n"
            "from ewbd.tools.distribute import map_chunks, sample_chunks\n"
            "from tests.distribute_chunks import marked_chunk\n"
            "try:\n"
            "    map_chunks(functools.partial(marked_chunk, seed=1, marks=sys.argv[1], sleep_s=1.5),\n"
            "               sample_chunks(40, 2), workers=2, dask='local')\n"
            "except KeyboardInterrupt:\n"
            "    sys.exit(130)\n")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: _marks(tmp_path, "start"), "a chunk started")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=WAIT_S)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert out == "" and err == ""
    pids = {pid for ps in _marks(tmp_path, "start").values() for pid in ps}
    assert pids and proc.pid not in pids
    _wait_for(lambda: not any(_alive(p) for p in pids), "the worker processes to end")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_dask_not_installed_one_line_exit_2(monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` now fails
    with pytest.raises(ConfigError) as ei:
        map_chunks(stats_chunk, [(0, 1)], workers=2, dask="local")
    assert str(ei.value) == "--dask needs dask.distributed: pip install -e '.[dask]'"
    assert ei.value.exit_code == 2


@pytest.mark.parametrize("address", ["locall", "http://127.0.0.1:8786", "tcp://127.0.0.1", "tcp://a b:1"])
def test_malformed_address_one_line_exit_2(address):
    with pytest.raises(ConfigError) as ei:
        map_chunks(stats_chunk, [(0, 1)], workers=1, dask=address)
    assert ei.value.exit_code == 2 and "\n" not in str(ei.value) and repr(address) in str(ei.value)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_scheduler_one_line_exit_2_within_the_timeout(capfd):
    address = f"tcp://127.0.0.1:{_closed_port()}"
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as ei:
        map_chunks(stats_chunk, [(0, 1)], workers=1, dask=address, connect_timeout_s=1.0)
    assert time.monotonic() - t0 < WAIT_S / 4  # bounded: it gave up, it did not hang
    msg = str(ei.value)
    assert ei.value.exit_code == 2 and "\n" not in msg and address in msg and "within 1 s" in msg
    assert capfd.readouterr().err == ""


def _start_cluster_processes(tmp_path: Path) -> tuple[list[subprocess.Popen], str]:
    """A scheduler and one worker process of their own (as on another machine): (processes, address)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    sched_file = tmp_path / "scheduler.json"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "cwd": ROOT, "env": env}
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)], **quiet)]
    procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file",
                                   str(sched_file), "--nworkers", "1", "--nthreads", "1", "--no-dashboard"],
                                  **quiet))
    _wait_for(lambda: sched_file.exists() and sched_file.stat().st_size, "the scheduler file")
    return procs, json.loads(sched_file.read_text())["address"]


def test_remote_scheduler_same_bits_then_lost_one_line_exit_3(reference, tmp_path, capfd):
    marks = tmp_path / "marks"
    marks.mkdir()
    procs, address = _start_cluster_processes(tmp_path)
    try:
        # the worker registers with the scheduler after it started: the first map waits for it
        out = map_chunks(functools.partial(stats_chunk, seed=SEED), sample_chunks(N, 5), workers=1, dask=address)
        assert _bits(out) == reference.tobytes()
        fn = functools.partial(marked_chunk, seed=SEED, marks=str(marks), sleep_s=1.0)
        t, box = _in_thread(map_chunks, fn, sample_chunks(N, 2), workers=1, dask=address,
                            connect_timeout_s=2.0)
        _wait_for(lambda: _marks(marks, "done"), "the first chunk done")
        procs[0].kill()  # the scheduler
        t.join(WAIT_S)
        assert not t.is_alive(), "map_chunks did not give up"
    finally:
        for p in procs:
            p.kill()
            p.wait(WAIT_S)
    exc = box.get("error")
    assert isinstance(exc, EwbdError) and exc.exit_code == 3, repr(exc)
    assert "\n" not in str(exc) and "lost the scheduler" in str(exc)
    assert capfd.readouterr().err == ""
