"""Padé approximation of a constant communication delay e^{-sT}: the thesis replaces every delay of
its linear models by a third-order one (§2.7.2, §3.3.3, App. C; Olfati-Saber & Murray 2004)."""

from __future__ import annotations

from math import factorial

import numpy as np
from numpy.typing import ArrayLike

SS = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _feedthrough() -> SS:
    return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.ones((1, 1))


def pade_coefficients(order: int) -> np.ndarray:
    """c_k = (2N-k)! N! / ((2N)! k! (N-k)!), k = 0..N: denominator sum c_k (sT)^k, numerator
    sum (-1)^k c_k (sT)^k (N = 3: [1, 1/2, 1/10, 1/120])."""
    N = order
    return np.array(
        [
            factorial(2 * N - k) * factorial(N) / (factorial(2 * N) * factorial(k) * factorial(N - k))
            for k in range(N + 1)
        ]
    )


def pade3(T: float) -> SS:
    """Third-order Padé approximation (§2.7.2), realised in companion form in s (our choice of realisation):
    A = [[0,1,0],[0,0,1],[-a0,-a1,-a2]], B = [0,0,1]^T, C = [2 a0, 0, 2 a2], D = -1 with
    a2 = 12/T, a1 = 60/T^2, a0 = 120/T^3. T = 0 gives a pure feed-through D = 1 with no states."""
    if T == 0:
        return _feedthrough()
    a0, a1, a2 = 120 / T**3, 60 / T**2, 12 / T
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-a0, -a1, -a2]])
    return A, np.array([[0.0], [0.0], [1.0]]), np.array([[2 * a0, 0.0, 2 * a2]]), -np.ones((1, 1))


def pade(T: float, order: int = 3) -> SS:
    """Order-N (N, N) Padé realisation in a well-scaled controllable canonical form (our choice; the
    realisation Simulink linearises to is not stated):
    A = (1/T) M, B = (1/T) e_1 with M the companion matrix of the monic denominator in p = sT, and
    C the coefficients of numerator - D * denominator; D = (-1)^N. For N = 3: A = (1/T)[[-12,-60,
    -120],[1,0,0],[0,1,0]], C = [24, 0, 240], D = -1 (a diagonal rescaling and reversal of the
    :func:`pade3` states, hence the same transfer function and per-state RC). T = 0: D = 1."""
    if not 1 <= order <= 5:
        raise ValueError("order must be 1..5")
    if T == 0:
        return _feedthrough()
    c = pade_coefficients(order)
    den = c[::-1] / c[-1]  # monic, descending powers of p
    D = (-1.0) ** order
    num = (np.array([(-1.0) ** k for k in range(order + 1)]) * c)[::-1] / c[-1]
    M = np.zeros((order, order))
    M[0] = -den[1:]
    M[1:, :-1] = np.eye(order - 1)
    B = np.zeros((order, 1))
    B[0, 0] = 1 / T
    return M / T, B, (num[1:] - D * den[1:])[None, :], np.full((1, 1), D)


def series_delay(A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike, T: float, order: int = 3) -> SS:
    """Delay every input channel of (A, B, C, D) by T through its own Padé block :func:`pade`
    (u -> R_N(s) u -> system). States: the plant's first, then order states per input channel."""
    A, B, C, D = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B, C, D))
    m = B.shape[1]
    Ap, Bp, Cp, Dp = pade(T, order)
    Ad, Bd, Cd, Dd = (np.kron(np.eye(m), M) for M in (Ap, Bp, Cp, Dp))
    n, nd = A.shape[0], Ad.shape[0]
    As = np.block([[A, B @ Cd], [np.zeros((nd, n)), Ad]])
    return As, np.vstack([B @ Dd, Bd]), np.hstack([C, D @ Cd]), D @ Dd
