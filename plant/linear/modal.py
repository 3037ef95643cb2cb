"""Modal analysis of a linear model dx/dt = A x + B u (thesis §3.2, §A.3.3).

Eigen-decomposition (3.3) with W = V^-1 (left eigenvectors are never normalised separately),
participation factors (3.4)-(3.6), eigenvalue sensitivity (3.2), root loci over a parameter
sweep, and the thesis' (phase, magnitude) eigenvalue display (Figs. 2.22, 2.27)."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import eig, solve
from scipy.optimize import linear_sum_assignment

COND_WARN = 1e10  # our choice: beyond it (clustered modes of identical converters) W = V^-1 is unreliable


def participation(V: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Normalised participation factors (3.6): P[j, i] = |V[j,i]| |W[i,j]| / sum_k |V[k,i]| |W[i,k]|.

    Rows are states, columns are modes; every column sums to 1. Invariant to eigenvector scaling
    and to any diagonal state scaling (x -> S x sends v -> S v, w^T -> w^T S^-1)."""
    M = np.abs(V) * np.abs(W).T
    return M / M.sum(axis=0)


@dataclass(frozen=True)
class ModalResult:
    """Eigenvalues ``lam`` [rad/s] sorted by real part (ties by imaginary part, as MATLAB
    ``sort(..., 'ComparisonMethod', 'real')``), right eigenvectors ``V`` (columns), left
    eigenvectors ``W = V^-1`` (rows w_i^T, w_i^T v_i = 1), participation ``P[j, i]`` (state j,
    mode i, (3.6)), state ``names`` and ``cond`` = cond(V)."""

    lam: np.ndarray
    V: np.ndarray
    W: np.ndarray
    P: np.ndarray
    names: list[str]
    cond: float

    @property
    def freq_hz(self) -> np.ndarray:
        """Oscillation frequency Im(lambda)/2pi [Hz]."""
        return self.lam.imag / (2 * np.pi)

    @property
    def lam_hz(self) -> np.ndarray:
        """Eigenvalues in Hz, lambda/2pi (the unit of the thesis' Tables A.3-A.4)."""
        return self.lam / (2 * np.pi)

    @property
    def damping(self) -> np.ndarray:
        """Damping ratio zeta = -Re(lambda)/|lambda| (1 for a zero eigenvalue by convention)."""
        mag = np.abs(self.lam)
        return np.divide(-self.lam.real, mag, out=np.ones_like(mag), where=mag > 0)

    def dominant_states(self, i: int, k: int = 3) -> list[tuple[str, float]]:
        """The k states with the largest participation in mode i, as (name, p_ji), descending."""
        order = np.argsort(-self.P[:, i], kind="stable")[:k]
        return [(self.names[j], float(self.P[j, i])) for j in order]


def modes(A: np.ndarray, names: Sequence[str] | None = None) -> ModalResult:
    """Eigen-decomposition (3.3) and participation factors (3.6) of A; warns if cond(V) > COND_WARN."""
    A = np.asarray(A, dtype=float)
    lam, V = eig(A)
    order = np.lexsort((lam.imag, lam.real))
    lam, V = lam[order], V[:, order]
    W = solve(V, np.eye(len(lam), dtype=V.dtype))
    cond = float(np.linalg.cond(V))
    if cond > COND_WARN:
        warnings.warn(
            f"eigenvector matrix is ill-conditioned (cond(V) = {cond:.2e}); "
            "participation factors are unreliable (clustered eigenvalues)",
            stacklevel=2,
        )
    names = list(names) if names is not None else [f"x{j + 1}" for j in range(len(lam))]
    return ModalResult(lam, V, W, participation(V, W), names, cond)


def eigenvalue_sensitivity(W: np.ndarray, V: np.ndarray, dA: np.ndarray) -> np.ndarray:
    """d lambda_i / d alpha = w_i^T (dA/d alpha) v_i / (w_i^T v_i) (3.2), for every mode i."""
    return np.einsum("ij,jk,ki->i", W, dA, V) / np.einsum("ij,ji->i", W, V)


def root_locus(build_A: Callable[[float], np.ndarray], values: Sequence[float]) -> np.ndarray:
    """Eigenvalue tracks over a parameter sweep: row s holds eig(build_A(values[s])), with column i
    following the same mode; modes are paired between consecutive steps by minimum total distance
    (nearest neighbour as an assignment problem)."""
    tracks = [np.sort_complex(np.linalg.eigvals(build_A(values[0])))]
    for v in values[1:]:
        lam = np.linalg.eigvals(build_A(v))
        _, col = linear_sum_assignment(np.abs(tracks[-1][:, None] - lam[None, :]))
        tracks.append(lam[col])
    return np.array(tracks)


def phase_magnitude(lam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Display coordinates of thesis Figs. 2.22, 2.27 (§2.7.2): for the eigenvalues with
    Im >= 0 only (the positive-imaginary member of each pair), returns (phase in degrees in
    [0, 360), magnitude |lambda|, stable) with stable iff 90 < phase < 270."""
    lam = np.asarray(lam)[np.asarray(lam).imag >= 0]
    phase = np.degrees(np.angle(lam)) % 360.0
    return phase, np.abs(lam), (phase > 90.0) & (phase < 270.0)


def parameter_sensitivity(
    build_A: Callable[[float], np.ndarray], alpha: float, rel_step: float = 1e-4
) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues of build_A(alpha) and their sensitivities d lambda_i / d alpha (3.2) to a model
    parameter: w_i^T (dA/d alpha) v_i, with dA/d alpha the central difference of the (exact) state
    matrices at alpha (1 +- rel_step); ``build_A`` re-solves the operating point for each value, so
    the sensitivity includes the parameter's effect on the equilibrium."""
    h = rel_step * max(abs(alpha), 1.0)
    m = modes(build_A(alpha))
    dA = (build_A(alpha + h) - build_A(alpha - h)) / (2 * h)
    return m.lam, eigenvalue_sensitivity(m.W, m.V, dA)
