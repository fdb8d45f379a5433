"""sim_backend.expm (numpy only) against scipy's matrix exponentials, and stacked against one by one.

The reference at 1e-12 relative is ``scipy.sparse.linalg.expm``: scipy's Python implementation of
the same algorithm (Al-Mohy & Higham 2009), independent of ours. ``scipy.linalg.expm`` (the C
one) is checked too, on the inputs where it is itself within 1e-13 of the exact exponential: in
scipy 1.17 its degree-13 result departs from the exact one by up to ~5e-12 relative on the 100 Hz
ZOH matrix, and up to ~2e-11 on the random matrices below of norm 30..300 -- its U carries an
extra scaled A^6 term (its output matches our evaluation with U + A^6 added to 1e-14) -- while
ours and scipy.sparse's stay within 2e-13 of a 50-digit mpmath reference on all of them.
Relative: each column's largest difference over that column's largest entry (the ZOH matrix's
columns have different units: metres, m/s, rad, rad/s, A; the input column in units per volt).
"""
import math

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse.linalg

from ewbd.config import load_config
from sim_backend.expm import expm
from sim_backend.model import continuous_model, zoh, zoh_stack

RTOL = 1e-12
RATES_HZ = [100.0, 300.0, 1000.0, 2000.0, 5000.0, 10000.0]


def _column_rel(actual: np.ndarray, expected: np.ndarray) -> float:
    scale = np.maximum(np.abs(expected).max(axis=-2), 1e-300)
    return float((np.abs(actual - expected).max(axis=-2) / scale).max())


def _augmented(geometry: str, mu: float, in_contact: bool, rate_hz: float) -> np.ndarray:
    config, _ = load_config(overrides=[f"plant.geometry={geometry}", f"plant.mu={mu!r}"])
    m = continuous_model(config.plant, in_contact=in_contact)
    aug = np.zeros((6, 6))
    aug[:5, :5], aug[:5, 5:] = m.A, m.B
    return aug / rate_hz


@pytest.mark.parametrize("geometry", ["optimized", "normal"])
@pytest.mark.parametrize("mu", [0.1, 0.3, 0.45])
@pytest.mark.parametrize("in_contact", [True, False])
@pytest.mark.parametrize("rate_hz", RATES_HZ)
def test_plant_zoh_matrix_matches_scipy(geometry, mu, in_contact, rate_hz):
    x = _augmented(geometry, mu, in_contact, rate_hz)
    ours = expm(x)
    assert _column_rel(ours, scipy.sparse.linalg.expm(x)) <= RTOL
    if rate_hz >= 300:  # where scipy.linalg.expm's own departure (above) is below 1e-13
        assert _column_rel(ours, scipy.linalg.expm(x)) <= RTOL


@pytest.mark.parametrize("n", [1, 2, 3, 5, 6, 8])
@pytest.mark.parametrize("norm", [1e-8, 1e-3, 0.1, 1.0, 5.0, 30.0, 100.0, 300.0])
def test_random_matrices_match_scipy(n, norm):
    rng = np.random.default_rng(1000 * n + int(math.log10(norm) * 10))
    for _ in range(10):
        a = rng.standard_normal((n, n))
        a *= norm / np.abs(a).sum(axis=0).max()  # 1-norm as given: from no scaling to many squarings
        ours = expm(a)
        ref = scipy.sparse.linalg.expm(a)
        assert np.abs(ours - ref).max() <= RTOL * np.abs(ref).max()
        if norm <= 5:  # where scipy.linalg.expm's degree-13 departure (above) stays below 1e-12
            ref = scipy.linalg.expm(a)
            assert np.abs(ours - ref).max() <= RTOL * np.abs(ref).max()


def test_stack_equals_one_by_one():
    """Each matrix gets its own degree and squarings: a stack of mixed norms, one call, equals the
    per-matrix calls exactly, whatever the leading shape."""
    rng = np.random.default_rng(5)
    scales = [1e-6, 1e-2, 0.2, 0.5, 2.0, 10.0, 100.0]
    a = np.stack([rng.standard_normal((6, 6)) * s for s in scales] + [_augmented("normal", 0.3, True, 100.0)])
    one_by_one = np.stack([expm(x) for x in a])
    np.testing.assert_array_equal(expm(a), one_by_one)
    np.testing.assert_array_equal(expm(a.reshape(2, 4, 6, 6)), one_by_one.reshape(2, 4, 6, 6))


def test_zero_and_scalar_and_diagonal():
    np.testing.assert_array_equal(expm(np.zeros((4, 4))), np.eye(4))
    assert expm(np.array([[0.7]]))[0, 0] == pytest.approx(math.exp(0.7), rel=1e-15)
    d = np.diag([-3.0, 0.5, 2.0])
    np.testing.assert_allclose(expm(d), np.diag(np.exp([-3.0, 0.5, 2.0])), rtol=1e-14)


def test_not_square_is_refused():
    with pytest.raises(ValueError, match="square"):
        expm(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="square"):
        expm(np.zeros(3))


@pytest.mark.parametrize("rate_hz", [100.0, 1000.0, 10000.0])
def test_zoh_stack_equals_zoh_per_plant(rate_hz):
    """zoh of a stack of plants (several mu, both contact states) equals zoh of each, and zoh
    equals the augmented exponential's blocks."""
    config, _ = load_config()
    models = [continuous_model(config.plant, mu=mu, in_contact=c) for mu in (0.1, 0.25, 0.4) for c in (True, False)]
    ad, bd = zoh_stack(np.stack([m.A for m in models]), np.stack([m.B for m in models]), 1 / rate_hz)
    assert ad.shape == (6, 5, 5) and bd.shape == (6, 5, 1)
    for i, m in enumerate(models):
        ad_i, bd_i = zoh(m, 1 / rate_hz)
        np.testing.assert_array_equal(ad[i], ad_i)
        np.testing.assert_array_equal(bd[i], bd_i)
    e = scipy.sparse.linalg.expm(_augmented(config.plant.geometry, config.plant.mu, True, rate_hz))
    ad0, bd0 = zoh(continuous_model(config.plant), 1 / rate_hz)
    assert _column_rel(np.hstack([ad0, bd0]), e[:5]) <= RTOL
