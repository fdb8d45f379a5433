"""Sensors between plant and controller: the encoder always quantized, gains, offsets, seeded noise."""
import math

import numpy as np
import pytest

from ewbd.config import load_config
from sim_backend.sensors import Sensors


def _sensors(*overrides):
    config, _ = load_config(overrides=list(overrides))
    return Sensors(config.sensors)


def test_encoder_is_quantized_to_counts_on_the_motor_shaft():
    s = _sensors()
    rad_per_count = 2 * math.pi / 4096
    for theta in (0.0, 0.4 * rad_per_count, 1.0, -1.0, 123.456):
        cur, counts, angle, force = s.read(theta, 0.0, 0.0)
        assert isinstance(counts, int)
        assert counts == math.floor(theta / rad_per_count)
        assert angle == pytest.approx(counts * rad_per_count) and 0 <= theta - angle < rad_per_count


def test_neutral_by_default():
    assert _sensors().read(1.0, 2.5, 1234.5)[0::3] == (2.5, 1234.5)


def test_gain_offset_and_seeded_noise():
    s = _sensors("sensors.load_cell_gain=1.01", "sensors.load_cell_offset_n=-20.0",
                 "sensors.load_cell_noise_std_n=5.0", "sensors.current_offset_a=0.1", "sensors.noise_seed=7")
    forces = np.array([s.read(0.0, 1.0, 1000.0)[3] for _ in range(4000)])
    assert forces.mean() == pytest.approx(1.01 * 1000.0 - 20.0, abs=0.5)
    assert forces.std() == pytest.approx(5.0, rel=0.1)
    assert s.read(0.0, 1.0, 0.0)[0] == pytest.approx(1.1)
    s.reset()  # same seed: the same sequence again
    again = np.array([s.read(0.0, 1.0, 1000.0)[3] for _ in range(4000)])
    np.testing.assert_array_equal(forces, again)
