"""Linear model-order reduction (thesis App. B eqs. B.1-B.6 and App. A §A.4.2): truncation,
residualisation (singular perturbation), balanced and modal
("reduced diagonal") residualisation, plus the RC-based selection helpers of thesis §3.4.3."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .modal import modes
from .relevance import balanced_realization

A22_COND_MAX = 1e12


@dataclass(frozen=True)
class Reduced:
    """Reduced model (A, B, C, D) on the kept states ``keep`` (indices into the full state vector, in
    their original order); the dropped states are x_lr = Kx x_r + Ku u (zero for truncation)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    keep: np.ndarray
    Kx: np.ndarray
    Ku: np.ndarray

    @property
    def ss(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self.A, self.B, self.C, self.D


def _split(n: int, keep: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    mask = np.zeros(n, dtype=bool)
    mask[np.asarray(keep)] = True
    return np.flatnonzero(mask), np.flatnonzero(~mask)


def _as_arrays(
    A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    A, B, C = (np.atleast_2d(np.asarray(M)) for M in (A, B, C))
    D = np.zeros((C.shape[0], B.shape[1])) if D is None else np.atleast_2d(np.asarray(D))
    return A, B, C, D


def truncate(A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike | None, keep: ArrayLike) -> Reduced:
    """Truncation (B.2): x_dot_r = A11 x_r + B1 u, y = C1 x_r + D u; the DC gain is generally lost."""
    A, B, C, D = _as_arrays(A, B, C, D)
    r, lr = _split(A.shape[0], keep)
    return Reduced(A[np.ix_(r, r)], B[r], C[:, r], D, r, np.zeros((len(lr), len(r))), np.zeros((len(lr), B.shape[1])))


def residualise(A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike | None, keep: ArrayLike) -> Reduced:
    """Residualisation (B.3)-(B.6): x_dot_lr = 0 gives x_lr = -A22^-1 (A21 x_r + B2 u) and
    A_r = A11 - A12 A22^-1 A21, B_r = B1 - A12 A22^-1 B2, C_r = C1 - C2 A22^-1 A21,
    D_r = D - C2 A22^-1 B2. Keeps G(0) when A is non-singular. Raises if A22 is singular."""
    A, B, C, D = _as_arrays(A, B, C, D)
    r, lr = _split(A.shape[0], keep)
    A22 = A[np.ix_(lr, lr)]
    if lr.size and np.linalg.cond(A22) > A22_COND_MAX:
        raise ValueError(
            "A22 of the eliminated states is singular (e.g. it contains a pure integrator); "
            "residualisation is undefined"
        )
    K = -np.linalg.solve(A22, np.hstack([A[np.ix_(lr, r)], B[lr]])) if lr.size else np.zeros((0, len(r) + B.shape[1]))
    Kx, Ku = K[:, : len(r)], K[:, len(r) :]
    A12, C2 = A[np.ix_(r, lr)], C[:, lr]
    return Reduced(A[np.ix_(r, r)] + A12 @ Kx, B[r] + A12 @ Ku, C[:, r] + C2 @ Kx, D + C2 @ Ku, r, Kx, Ku)


def balanced_reduce(
    A: ArrayLike, B: ArrayLike, C: ArrayLike, D: ArrayLike | None, r: int, method: str = "residualise"
) -> Reduced:
    """Reduced-order balanced realisation (§A.4.2): balance ((3.9)-(3.11), Laub et al. 1987), keep the r balanced
    states with the largest HSVs, residualise (DC gain kept) or truncate (bound 2 sum of neglected g)
    the others. The states are balanced states, not physical ones."""
    A, B, C, D = _as_arrays(A, B, C, D)
    bal = balanced_realization(A, B, C)
    reduce = {"residualise": residualise, "truncate": truncate}[method]
    return reduce(bal.T @ A @ bal.Tinv, bal.T @ B, C @ bal.Tinv, D, np.arange(r))


def modal_reduce(
    A: ArrayLike,
    B: ArrayLike,
    C: ArrayLike,
    D: ArrayLike | None,
    keep_modes: Sequence[int],
    method: str = "residualise",
) -> Reduced:
    """ "Reduced diagonal" model (§A.4.2): modal coordinates, then residualise (or truncate) the
    modes not in ``keep_modes`` (indices into :func:`modes` order; must be closed under complex
    conjugation). A real invariant-subspace basis (Re v, Im v per pair) is used, so the reduced
    model is real and block-diagonal in the kept modes, and residualisation keeps G(0)."""
    A, B, C, D = _as_arrays(A, B, C, D)
    m = modes(A)
    kept = np.zeros(len(m.lam), dtype=bool)
    kept[np.asarray(keep_modes, dtype=int)] = True
    if not np.allclose(np.sort_complex(m.lam[kept]), np.sort_complex(m.lam[kept].conj())):
        raise ValueError("keep_modes must be closed under complex conjugation")

    def basis(sel):
        up = sel & (m.lam.imag >= 0)
        Vs = m.V[:, up]
        return np.hstack([Vs.real, Vs[:, m.lam[up].imag > 0].imag])

    Tinv = np.hstack([basis(kept), basis(~kept)])
    T = np.linalg.inv(Tinv)
    reduce = {"residualise": residualise, "truncate": truncate}[method]
    return reduce(T @ A @ Tinv, T @ B, C @ Tinv, D, np.arange(kept.sum()))


def select_by_threshold(rc: np.ndarray, threshold: float) -> np.ndarray:
    """Indices (ascending) of the states with RC >= threshold; use the same normalisation as the
    threshold (by our reading the thresholds of §A.4.2 are sum-normalised, as VFlexP's RC; the Ch. 3
    tables are max-normalised, (3.15))."""
    return np.flatnonzero(np.asarray(rc) >= threshold)


def accumulated_relevance(rc: np.ndarray) -> np.ndarray:
    """A(k) = sum of the top-k RC / sum of all RC, k = 1..n (thesis Figs. 3.5, 3.7, 3.10)."""
    s = np.sort(np.asarray(rc, dtype=float))[::-1]
    return np.cumsum(s) / s.sum()
