"""Matrix exponential in numpy alone: scaling and squaring with Padé approximants, on stacks.

The one rule: each matrix of a stack (..., n, n) gets exactly the treatment it would get alone
-- the same Padé degree m and the same number of squarings s, chosen per matrix -- so a stacked
call equals the per-matrix calls, and both follow scipy.linalg.expm's choice (Al-Mohy & Higham,
"A new scaling and squaring algorithm for the matrix exponential", SIAM J. Matrix Anal. Appl.
31(3), 2009, Algorithm 3.1, with exact 1-norms of the powers; Higham 2005 for the Padé forms).
numpy only: importing scipy.linalg costs ~0.15 s of every command's start-up.
"""
from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

#: Padé degrees and the 1-norm bounds theta_m under which degree m needs no scaling (AMH09
#: Table 3.1; theta_13 = 4.25 as in Algorithm 3.1, the backward-error correction ell makes up the rest)
DEGREES = (3, 5, 7, 9, 13)
THETA = {3: 1.495585217958292e-2, 5: 2.539398330063230e-1, 7: 9.504178996162932e-1,
         9: 2.097847961257068e0, 13: 4.25}


def _pade_coefficients(m: int) -> tuple[float, ...]:
    """b_0..b_m of the [m/m] Padé numerator of exp, scaled so that b_m = 1: (2m-j)! / (j! (m-j)!)."""
    f = math.factorial
    return tuple(float(f(2 * m - j) // (f(j) * f(m - j))) for j in range(m + 1))


def _ell_coefficient(m: int) -> float:
    """u / |c_{2m+1}|, c_{2m+1} = (m!)^2 / ((2m)! (2m+1)!) the leading term of exp(x) - r_m(x)."""
    f = math.factorial
    return float(Fraction(1, 2 ** 53) / Fraction(f(m) ** 2, f(2 * m) * f(2 * m + 1)))


_B = {m: _pade_coefficients(m) for m in DEGREES}
_ELL = {m: _ell_coefficient(m) for m in DEGREES}


def expm(a: np.ndarray) -> np.ndarray:
    """exp of each square matrix of ``a`` (..., n, n), real float64."""
    a = np.asarray(a, dtype=float)
    if a.ndim < 2 or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"expm: need square matrices (..., n, n), got shape {a.shape}")
    shape, n = a.shape, a.shape[-1]
    if a.size == 0:
        return np.empty(shape)
    if n == 1:  # a scalar's exponential is exp itself (as scipy's)
        return np.exp(a)
    flat = a.reshape(-1, n, n)
    out = np.empty_like(flat)
    powers = _Powers(flat)
    degree, scale = powers.degree_and_scaling()
    for m in DEGREES:
        sel = np.flatnonzero(degree == m)
        if sel.size:
            out[sel] = _squared(_pade(powers, sel, m, scale[sel]), scale[sel])
    return out.reshape(shape)


class _Powers:
    """A, A^2, A^4, A^6, A^8 of a stack (k, n, n), and |A|^T for the 1-norms of |A|'s powers."""

    def __init__(self, a: np.ndarray):
        self.a = a
        self.abs_t = np.abs(a).swapaxes(-1, -2)  # |A|^T v: the column sums, v = ones -> ||A||_1
        self.a2 = a @ a
        self.a4 = self.a2 @ self.a2
        self.a6 = self.a2 @ self.a4  # the products in scipy's order
        self.a8 = self.a4 @ self.a4

    def degree_and_scaling(self) -> tuple[np.ndarray, np.ndarray]:
        """Per matrix: the smallest degree m whose bound holds with ell_m = 0, else 13 and s."""
        k = self.a.shape[0]
        d4, d6, d8 = (_norm1(p) ** (1 / j) for p, j in ((self.a4, 4), (self.a6, 6), (self.a8, 8)))
        eta = {3: np.maximum(d4, d6), 5: np.maximum(d4, d6), 7: np.maximum(d6, d8), 9: np.maximum(d6, d8)}
        degree = np.zeros(k, dtype=int)
        spins = _spins(self.abs_t, np.ones(self.a.shape[:2]), 1)
        norm_a = spins.max(axis=-1)
        done = 1
        for m in (3, 5, 7, 9):
            spins = _spins(self.abs_t, spins, 2 * m + 1 - done)  # |A|^(2m+1) applied to ones
            done = 2 * m + 1
            fits = (degree == 0) & (eta[m] < THETA[m]) & (_ell(spins, norm_a, m) == 0)
            degree[fits] = m
        scale = np.zeros(k, dtype=int)
        rest = degree == 0
        degree[rest] = 13
        if rest.any():
            scale[rest] = self._scaling_13(rest, eta[9][rest], norm_a[rest])
        return degree, scale

    def _scaling_13(self, rest: np.ndarray, eta2: np.ndarray, norm_a: np.ndarray) -> np.ndarray:
        """s = ceil(log2(eta_4 / theta_13)), then + ell_13 of 2^-s A (AMH09 Algorithm 3.1)."""
        d8 = _norm1(self.a8[rest]) ** (1 / 8)
        d10 = _norm1(self.a4[rest] @ self.a6[rest]) ** (1 / 10)
        eta4 = np.minimum(eta2, np.maximum(d8, d10))
        with np.errstate(divide="ignore"):  # a zero matrix: log2(0) = -inf, s = 0
            s = np.maximum(np.ceil(np.log2(eta4 / THETA[13])), 0).astype(int)
        factor = np.ldexp(1.0, -s)  # a power of two: scaling is exact
        abs_t = self.abs_t[rest] * factor[:, None, None]
        spins = _spins(abs_t, np.ones(abs_t.shape[:2]), 27)
        return s + _ell(spins, norm_a * factor, 13)


def _norm1(x: np.ndarray) -> np.ndarray:
    """1-norm of each matrix: the largest column sum of |x|."""
    return np.abs(x).sum(axis=-2).max(axis=-1)


def _spins(abs_t: np.ndarray, v: np.ndarray, times: int) -> np.ndarray:
    """(|A|^T)^times v for each matrix: its largest entry is ||(|A|^p)||_1 when v started as ones."""
    for _ in range(times):
        v = (abs_t @ v[..., None])[..., 0]
    return v


def _ell(spins: np.ndarray, norm_a: np.ndarray, m: int) -> np.ndarray:
    """AMH09's ell_m: the squarings the backward error of r_m asks for, from ||(|A|^(2m+1))||_1."""
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        x = np.ceil(np.log2(spins.max(axis=-1) / norm_a / _ELL[m]) / (2 * m))
    # a zero matrix gives 0/0: no squaring (as scipy's int cast of NaN does on x86-64)
    x = np.where(np.isnan(x), 0.0, x)
    return np.maximum(np.minimum(x, 1 << 30), 0).astype(int)


def _pade(p: _Powers, sel: np.ndarray, m: int, s: np.ndarray) -> np.ndarray:
    """r_m(2^-s A) = (V - U)^-1 (V + U), written as I + 2 (V - U)^-1 U (as scipy does)."""
    b = _B[m]
    f = np.ldexp(1.0, -s)[:, None, None]
    a, a2, a4, a6 = p.a[sel] * f, p.a2[sel] * f ** 2, p.a4[sel] * f ** 4, p.a6[sel] * f ** 6
    eye = np.eye(a.shape[-1])
    if m == 3:
        u = a @ a2 + b[1] * a
        v = b[2] * a2 + b[0] * eye
    elif m == 5:
        u = a @ (a4 + b[3] * a2 + b[1] * eye)
        v = b[4] * a4 + b[2] * a2 + b[0] * eye
    elif m == 7:
        u = a @ (a6 + b[5] * a4 + b[3] * a2 + b[1] * eye)
        v = b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * eye
    elif m == 9:
        a8 = p.a8[sel] * f ** 8
        u = a @ (a8 + b[7] * a6 + b[5] * a4 + b[3] * a2 + b[1] * eye)
        v = b[8] * a8 + b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * eye
    else:  # 13: a6 carries both halves (Higham 2005, (2.5))
        u = a @ (a6 @ (a6 + b[11] * a4 + b[9] * a2) + b[7] * a6 + b[5] * a4 + b[3] * a2 + b[1] * eye)
        v = a6 @ (b[12] * a6 + b[10] * a4 + b[8] * a2) + b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * eye
    return eye + 2 * np.linalg.solve(v - u, u)


def _squared(r: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Each r[i] squared s[i] times: the ones that need more go on alone."""
    for step in range(int(s.max(initial=0))):
        more = s > step
        r[more] = r[more] @ r[more]
    return r
