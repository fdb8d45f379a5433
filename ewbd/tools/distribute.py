"""Runs the chunks of a sweep: in-process, on a process pool, or on Dask (a LocalCluster on this
machine, or the workers of a running scheduler at tcp://HOST:PORT).

The one rule: ``map_chunks(fn, chunks, ...)`` is ``[fn(c) for c in chunks]``, in the order of
``chunks``, whichever way the chunks run. That holds because the caller's ``fn`` is a pure function
of its chunk (a sweep seeds each sample by its index), so a chunk that Dask runs again after
losing its worker gives the same result, and no worker's state reaches another chunk.

``fn`` and the chunks are pickled: ``fn`` is a module-level function (or a ``functools.partial``
of one) that the workers import by module name.
"""
from __future__ import annotations

import logging
import os
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures import as_completed as pool_completed
from contextlib import ExitStack, contextmanager, suppress
from typing import Any

from ewbd.errors import ConfigError, EwbdError

#: how often Dask runs a chunk again that raised; a chunk whose worker died is run again by the
#: scheduler anyway (up to its ``distributed.scheduler.allowed-failures``, 3 by default)
RETRIES = 2
#: how long to try to reach a scheduler at tcp://HOST:PORT before giving up
CONNECT_TIMEOUT_S = 10.0
#: how long closing a LocalCluster may take before we leave its workers to end with this process
CLOSE_TIMEOUT_S = 60.0
#: distributed's loggers at CRITICAL, as its worker processes read it (DASK_LOGGING) when they start
_QUIET_LOGGING = repr({name: "critical" for name in ("distributed", "distributed.client", "distributed.gc",
                                                     "tornado", "tornado.application", "bokeh")})
_ADDRESS = re.compile(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+):\d{1,5}")
_INSTALL_HINT = "--dask needs dask.distributed: pip install -e '.[dask]'"


def sample_chunks(n_samples: int, chunk_size: int) -> list[tuple[int, int]]:
    """[(start, stop), ...] covering range(n_samples) in chunks of chunk_size (the last may be shorter)."""
    if chunk_size < 1:
        raise ConfigError(f"chunk size must be at least 1 sample, got {chunk_size}")
    return [(a, min(a + chunk_size, n_samples)) for a in range(0, n_samples, chunk_size)]


def map_chunks(fn: Callable[[Any], Any], chunks: Sequence, *, workers: int, dask: str | None = None,
               progress: bool = False, desc: str = "",
               connect_timeout_s: float = CONNECT_TIMEOUT_S) -> list:
    """``[fn(c) for c in chunks]``. dask None: in this process (workers <= 1) or on a pool of
    ``workers`` processes; "local": a LocalCluster of ``workers`` one-thread worker processes;
    "tcp://HOST:PORT": the workers of that scheduler (``workers`` is then theirs, not ours).
    ``progress``: a tqdm bar of chunks done on stderr."""
    chunks = list(chunks)
    if dask is not None and dask != "local" and not _ADDRESS.fullmatch(dask):
        raise ConfigError(f"--dask {dask!r}: expected 'local' or a scheduler address tcp://HOST:PORT")
    with _bar(len(chunks), progress, desc) as bar:
        if dask is not None:
            return _on_dask(fn, chunks, workers, dask, bar, connect_timeout_s)
        if workers > 1 and chunks:
            return _on_pool(fn, chunks, workers, bar)
        out = []
        for c in chunks:
            out.append(fn(c))
            bar.update(1)
        return out


def _bar(total: int, enabled: bool, desc: str) -> Any:
    from tqdm import tqdm
    return tqdm(total=total, desc=desc or None, unit="chunk", file=sys.stderr, disable=not enabled,
                leave=False, dynamic_ncols=True)


def _on_pool(fn: Callable, chunks: list, workers: int, bar: Any) -> list:
    ex = ProcessPoolExecutor(max_workers=min(workers, len(chunks)))
    try:
        futures = {ex.submit(fn, c): i for i, c in enumerate(chunks)}
        out: list = [None] * len(chunks)
        for f in pool_completed(futures):
            out[futures[f]] = f.result()
            bar.update(1)
    except BaseException:
        # an error or Ctrl-C: drop the chunks not started rather than wait for them all
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)
    return out


def _import_distributed() -> Any:
    try:
        import distributed
    except ImportError:
        raise ConfigError(_INSTALL_HINT) from None
    return distributed


def _on_dask(fn: Callable, chunks: list, workers: int, where: str, bar: Any, timeout_s: float) -> list:
    distributed = _import_distributed()
    with _quiet_dask_logs(), ExitStack() as stack:  # closed in reverse: the client, then the cluster
        if where == "local":
            cluster = stack.enter_context(_local_cluster(distributed, max(1, workers)))
            client = stack.enter_context(distributed.Client(cluster, set_as_default=False))
        else:
            try:
                client = stack.enter_context(distributed.Client(where, timeout=timeout_s, set_as_default=False))
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"--dask {where}: no Dask scheduler answered within {timeout_s:g} s "
                                  f"({_first_line(exc)})") from None
        return _gather(distributed, client, fn, chunks, bar)


@contextmanager
def _local_cluster(distributed: Any, workers: int) -> Iterator[Any]:
    # loopback only; the scheduler's HTTP server on a free port (with dashboard_address None it still
    # binds 8787 first and warns on stderr when that is taken)
    cluster = distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL)
    try:
        yield cluster
    finally:
        # closing while a nanny restarts a worker that died races in distributed: a traceback on
        # stderr, an AssertionError (can only join a started process), a hang (2024.1). So first the
        # workers back (at once unless one died), then close, both bounded; if either fails, the
        # chunks are done or their error is on its way, and the workers are daemonic children of
        # this process that end with it
        with suppress(Exception):
            cluster.wait_for_workers(workers, timeout=CLOSE_TIMEOUT_S)
        with suppress(Exception):
            cluster.close(timeout=CLOSE_TIMEOUT_S)


def _gather(distributed: Any, client: Any, fn: Callable, chunks: list, bar: Any) -> list:
    futures = client.map(fn, chunks, pure=False, retries=RETRIES)
    index = {f.key: i for i, f in enumerate(futures)}
    out: list = [None] * len(chunks)
    done = 0
    try:
        # with_results: the client fetches each result as its chunk ends (half the wall time per
        # task of a result() call per future); a chunk's own exception is raised here
        for f, result in distributed.as_completed(futures, loop=client.loop, with_results=True):
            if f.cancelled():  # the client cancels every future when it loses the scheduler
                raise distributed.CancelledError(_first_line(result) if isinstance(result, BaseException) else "")
            out[index[f.key]] = result
            done += 1
            bar.update(1)
    except distributed.KilledWorker:
        raise EwbdError(f"Dask: gave up on a chunk after {done} of {len(chunks)}: every worker that ran it "
                        "died (out of memory?)") from None
    except (distributed.CancelledError, OSError) as exc:
        raise EwbdError(f"Dask: lost the scheduler after {done} of {len(chunks)} chunks "
                        f"({_first_line(exc) or type(exc).__name__})") from None
    return out


@contextmanager
def _quiet_dask_logs(level: int = logging.CRITICAL) -> Iterator[None]:
    """distributed logs to stderr at INFO by itself; a user sees the bar and our one-line errors.
    Here: each of its configured loggers (distributed, distributed.client, ...) has a handler of its
    own; in the worker processes that start meanwhile: DASK_LOGGING, read as they import distributed
    (before any worker logs). A DASK_LOGGING of the user's own is theirs: then nothing changes."""
    if "DASK_LOGGING" in os.environ:
        yield
        return
    names = [n for n in list(logging.root.manager.loggerDict) if n.split(".")[0] in ("distributed", "tornado")]
    handlers = [h for n in names for h in logging.getLogger(n).handlers if isinstance(h, logging.StreamHandler)]
    before = [h.level for h in handlers]
    for h in handlers:
        h.setLevel(level)
    os.environ["DASK_LOGGING"] = _QUIET_LOGGING
    try:
        yield
    finally:
        os.environ.pop("DASK_LOGGING", None)
        for h, lv in zip(handlers, before):
            h.setLevel(lv)


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [""])[0]
