"""Sensors between plant and controller (reference section 6).

The encoder is always quantized (counts on the motor shaft, unwrapped integer); the
load cell and current sensor have a gain, an offset and optional seeded Gaussian
noise, all neutral by default. The noise is one stream per seed: numpy's default
generator, one standard normal per noisy sensor and period, the load cell's first,
so the batched sensors (``BatchSensors``) draw a sample's noise as the scalar ones do.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from sim_backend.params import SensorParams

_TWO_PI = 2.0 * math.pi
_floor = math.floor  # read() runs every period: one name, not math's attribute


class SensorReading(NamedTuple):
    current_a: float
    encoder_counts: int
    encoder_angle_rad: float
    force_n: float


class Sensors:
    def __init__(self, params: SensorParams):
        self.params = params
        self._counts_per_rad = params.encoder_counts_per_rev / _TWO_PI
        self._rad_per_count = _TWO_PI / params.encoder_counts_per_rev
        # plain floats on self: read() runs every period and attribute chains cost
        self._f_gain, self._f_off, self._f_std = (params.load_cell_gain, params.load_cell_offset_n,
                                                  params.load_cell_noise_std_n)
        self._i_gain, self._i_off, self._i_std = params.current_gain, params.current_offset_a, params.current_noise_std_a
        self._noisy = self._f_std > 0 or self._i_std > 0
        self.reset()

    def reset(self) -> None:
        self._normals = _Normals(self.params.noise_seed)

    def read(self, theta_m_rad: float, i_m_a: float, clamp_force_n: float) -> tuple[float, int, float, float]:
        """(current_a, encoder_counts, encoder_angle_rad, force_n): the fields of SensorReading."""
        counts = _floor(theta_m_rad * self._counts_per_rad)
        force = self._f_gain * clamp_force_n + self._f_off
        current = self._i_gain * i_m_a + self._i_off
        if self._noisy:
            if self._f_std > 0:
                force += self._f_std * self._normals.next()
            if self._i_std > 0:
                current += self._i_std * self._normals.next()
        return current, counts, counts * self._rad_per_count, force

    def reading(self, theta_m_rad: float, i_m_a: float, clamp_force_n: float) -> SensorReading:
        """The same as ``read``, with names (for callers off the hot path)."""
        return SensorReading(*self.read(theta_m_rad, i_m_a, clamp_force_n))


class _Normals:
    """Standard normals of one seed, drawn from numpy in blocks (the same stream as one draw at a time)."""

    BLOCK = 4096

    def __init__(self, seed: int):
        self._seed = seed
        self._rng: np.random.Generator | None = None  # at the first draw: noise-free runs skip numpy.random's import
        self._block: list[float] = []
        self._k = 0

    def next(self) -> float:
        if self._k == len(self._block):
            if self._rng is None:
                self._rng = np.random.default_rng(self._seed)
            self._block = self._rng.standard_normal(self.BLOCK).tolist()
            self._k = 0
        self._k += 1
        return self._block[self._k - 1]


class BatchSensors:
    """The sensors of N samples at once (the batched engine's ``Sensors``): each key of
    ``SensorParams`` the base value or an array over the samples, and each sample's noise drawn
    from its own seed as ``Sensors`` draws it, for ``ticks`` periods ahead."""

    def __init__(self, base: SensorParams, overrides: Mapping[str, Any], n: int, ticks: int):
        unknown = sorted(set(overrides) - set(type(base).model_fields))
        if unknown:
            raise KeyError(f"sensors has no key {unknown[0]!r}")

        def value(name: str) -> np.ndarray:
            return np.broadcast_to(np.asarray(overrides.get(name, getattr(base, name))), (n,))
        cpr = value("encoder_counts_per_rev").astype(float)
        self._counts_per_rad, self._rad_per_count = cpr / _TWO_PI, _TWO_PI / cpr
        self._f_gain, self._f_off = value("load_cell_gain"), value("load_cell_offset_n")
        self._i_gain, self._i_off = value("current_gain"), value("current_offset_a")
        self._f_neutral = bool(np.all(self._f_gain == 1.0) and np.all(self._f_off == 0.0))
        self._i_neutral = bool(np.all(self._i_gain == 1.0) and np.all(self._i_off == 0.0))
        self._force_noise, self._current_noise = _batch_noise(
            value("load_cell_noise_std_n").astype(float), value("current_noise_std_a").astype(float),
            value("noise_seed"), ticks)

    def read(self, k: int, i_m_a: np.ndarray, clamp_force_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(current_a, force_n) of period ``k``: what the controller and the log read (a neutral gain and
        offset, 1 and 0, skipped: 1 x + 0 is x)."""
        force = clamp_force_n if self._f_neutral else self._f_gain * clamp_force_n + self._f_off
        current = i_m_a if self._i_neutral else self._i_gain * i_m_a + self._i_off
        if self._force_noise is not None:
            force = force + self._force_noise[k]
        if self._current_noise is not None:
            current = current + self._current_noise[k]
        return current, force

    def encoder(self, theta_m_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(encoder_counts, encoder_angle_rad) of the motor angle from rest."""
        counts = np.floor(theta_m_rad * self._counts_per_rad)
        return counts.astype(np.int64), counts * self._rad_per_count


def _batch_noise(f_std: np.ndarray, i_std: np.ndarray, seeds: np.ndarray,
                 ticks: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(ticks, N) noise of the load cell and the current sensor (None where no sample has any)."""
    n = len(seeds)
    fn = np.zeros((ticks, n)) if np.any(f_std > 0) else None
    cn = np.zeros((ticks, n)) if np.any(i_std > 0) else None
    streams: dict[tuple[int, bool, bool], np.ndarray] = {}
    for j in range(n):
        has_f, has_i = bool(f_std[j] > 0), bool(i_std[j] > 0)
        if not (has_f or has_i):
            continue
        key = (int(seeds[j]), has_f, has_i)
        z = streams.get(key)
        if z is None:  # samples of one seed share the stream (common random numbers)
            z = streams[key] = np.random.default_rng(key[0]).standard_normal((ticks, has_f + has_i))
        if has_f:
            fn[:, j] = f_std[j] * z[:, 0]
        if has_i:
            cn[:, j] = i_std[j] * z[:, 1 if has_f else 0]
    return fn, cn
