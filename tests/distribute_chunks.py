"""Chunk functions for tests/test_distribute.py, in a module of their own so that pool and Dask
worker processes import them by name (tests.distribute_chunks).

Each is a pure function of its chunk (start, stop): every sample is seeded by its index, so the
result does not depend on how the samples are chunked or which process runs them.
"""
from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np


def sample_stats(i: int, seed: int, n_steps: int = 400) -> np.ndarray:
    """One sample: a random stable 4-state linear system stepped n_steps from a random state, then
    its spectral radius, the final state, and the peak and RMS of the first state."""
    rng = np.random.default_rng([seed, i])
    a = rng.standard_normal((4, 4))
    a *= 0.95 / max(abs(np.linalg.eigvals(a)))
    b = rng.standard_normal(4)
    u = rng.uniform(-1.0, 1.0, n_steps)
    x = rng.standard_normal(4)
    first = np.empty(n_steps)
    for k in range(n_steps):
        x = a @ x + b * u[k]
        first[k] = x[0]
    rho = max(abs(np.linalg.eigvals(a)))
    return np.concatenate([[rho], x, [np.max(np.abs(first)), np.sqrt(np.mean(first ** 2))]])


def stats_chunk(chunk: tuple[int, int], seed: int) -> np.ndarray:
    """(stop - start, 7): sample_stats of every sample of the chunk."""
    start, stop = chunk
    return np.array([sample_stats(i, seed) for i in range(start, stop)]).reshape(stop - start, 7)


def marked_chunk(chunk: tuple[int, int], seed: int, marks: str, sleep_s: float) -> np.ndarray:
    """stats_chunk after sleep_s, leaving files in marks: start-<start>-<pid> (holding the wall
    time it started) before the sleep and done-<start>-<pid> after, so a test can see which
    process runs which chunk and kill one mid-chunk."""
    pid = os.getpid()
    Path(marks, f"start-{chunk[0]}-{pid}").write_text(repr(time.time()))
    time.sleep(sleep_s)
    out = stats_chunk(chunk, seed)
    Path(marks, f"done-{chunk[0]}-{pid}").write_text("")
    return out



def failing_chunk(chunk: tuple[int, int], bad_start: int) -> int:
    """The number of samples of the chunk, except the chunk starting at bad_start: ValueError."""
    if chunk[0] == bad_start:
        raise ValueError(f"chunk {chunk[0]} failed")
    return chunk[1] - chunk[0]


def dying_chunk(chunk: tuple[int, int], bad_start: int) -> int:
    """As failing_chunk, but the chunk starting at bad_start kills its own process (as the kernel's
    OOM killer would)."""
    if chunk[0] == bad_start:
        os.kill(os.getpid(), signal.SIGKILL)
    return chunk[1] - chunk[0]
