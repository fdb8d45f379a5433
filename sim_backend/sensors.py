"""Sensors between plant and controller (reference section 6).

The encoder is always quantized (counts on the motor shaft, unwrapped integer); the
load cell and current sensor have a gain, an offset and optional seeded Gaussian
noise, all neutral by default.
"""
from __future__ import annotations

import math
import random
from typing import NamedTuple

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
        self._rng = random.Random(params.noise_seed)

    def reset(self) -> None:
        self._rng = random.Random(self.params.noise_seed)

    def read(self, theta_m_rad: float, i_m_a: float, clamp_force_n: float) -> tuple[float, int, float, float]:
        """(current_a, encoder_counts, encoder_angle_rad, force_n): the fields of SensorReading."""
        counts = _floor(theta_m_rad * self._counts_per_rad)
        force = self._f_gain * clamp_force_n + self._f_off
        current = self._i_gain * i_m_a + self._i_off
        if self._noisy:
            if self._f_std > 0:
                force += self._rng.gauss(0.0, self._f_std)
            if self._i_std > 0:
                current += self._rng.gauss(0.0, self._i_std)
        return current, counts, counts * self._rad_per_count, force

    def reading(self, theta_m_rad: float, i_m_a: float, clamp_force_n: float) -> SensorReading:
        """The same as ``read``, with names (for callers off the hot path)."""
        return SensorReading(*self.read(theta_m_rad, i_m_a, clamp_force_n))
