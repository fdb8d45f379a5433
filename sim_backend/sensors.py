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
        self._noisy = params.load_cell_noise_std_n > 0 or params.current_noise_std_a > 0
        self._rng = random.Random(params.noise_seed)

    def reset(self) -> None:
        self._rng = random.Random(self.params.noise_seed)

    def read(self, theta_m_rad: float, i_m_a: float, clamp_force_n: float) -> SensorReading:
        p = self.params
        counts = math.floor(theta_m_rad * self._counts_per_rad)
        force = p.load_cell_gain * clamp_force_n + p.load_cell_offset_n
        current = p.current_gain * i_m_a + p.current_offset_a
        if self._noisy:
            if p.load_cell_noise_std_n > 0:
                force += self._rng.gauss(0.0, p.load_cell_noise_std_n)
            if p.current_noise_std_a > 0:
                current += self._rng.gauss(0.0, p.current_noise_std_a)
        return SensorReading(current, counts, counts * self._rad_per_count, force)
