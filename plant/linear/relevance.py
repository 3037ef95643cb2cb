"""State relevance (relevance coefficient, RC) of a stable linear model (thesis §3.3,
Tomás-Martín et al. 2023).

Stages: Gramians (3.8) -> square-root balanced realisation (3.9)-(3.11) -> participation of the
balanced system -> eigenvalue relevance (3.12)-(3.13) -> state relevance (3.14)-(3.15). The thesis
uses MATLAB's balreal; the numerical safeguards (residual checks, scaling, floors, the handling of
unstable and non-minimal systems) are our own, described in each function."""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import block_diag, eigh, matrix_balance, schur, solve_continuous_lyapunov, solve_sylvester, svd

from .modal import ModalResult, modes, participation

RESIDUAL_WARN = 1e-8  # relative Lyapunov residual above which a solve is suspect
MINIMAL_TOL = 1e-10  # scaled modal controllability / observability below which a mode is non-minimal
HSV_GAP_WARN = 1e-8  # relative gap below which two HSVs count as repeated (P_bar not unique)


def _lyap(A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Solve A X + X A^T + Q = 0, symmetrise, warn on a relative residual above RESIDUAL_WARN."""
    X = solve_continuous_lyapunov(A, -Q)
    X = (X + X.T) / 2
    res = np.linalg.norm(A @ X + X @ A.T + Q) / max(np.linalg.norm(Q), np.finfo(float).tiny)
    if res > RESIDUAL_WARN:
        warnings.warn(f"Lyapunov residual {res:.1e} exceeds {RESIDUAL_WARN:.0e}", stacklevel=3)
    return X


def gramians(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Controllability and observability Gramians (3.8): A Wc + Wc A^T + B B^T = 0 and
    A^T Wo + Wo A + C^T C = 0 (the thesis' W_c^2, W_o^2)."""
    return _lyap(A, B @ B.T), _lyap(A.T, C.T @ C)


def _psd_factor(X: np.ndarray) -> np.ndarray:
    """L with X = L L^T for a numerically semidefinite X (eigenvalues clipped at 0, where a Cholesky
    factorisation would fail)."""
    lam, Q = eigh(X)
    return Q * np.sqrt(np.clip(lam, 0.0, None))


def _sqrt_balance(A, B, C):
    """Square-root balancing (Laub et al. 1987, as MATLAB's balreal) of a stable (A, B, C) after an exact
    power-of-two diagonal pre-scaling (microgrid time constants span 1e-6 to 1e-1 s, Fig. 3.4; the RC is
    invariant to a diagonal state scaling, so it improves accuracy only). Returns (Mb, Nb, g) with Mb Nb = diag(g),
    T = diag(g)^-1/2 Mb and T^-1 = Nb diag(g)^-1/2 in the original coordinates."""
    _, (d, _) = matrix_balance(A, permute=False, separate=True)
    Wc, Wo = gramians(A * d / d[:, None], B / d[:, None], C * d)
    Lc, Lo = _psd_factor(Wc), _psd_factor(Wo)
    U, g, Vt = svd(Lo.T @ Lc)
    return (U.T @ Lo.T) / d, d[:, None] * (Lc @ Vt.T), g


@dataclass(frozen=True)
class Balanced:
    """Balanced realisation x_bar = T x (3.9). ``g`` are the Hankel singular values (descending for
    the stable part; ``g_unstable`` for the appended unstable part). ``Mb``, ``Nb`` are the
    unscaled factors (T = diag(d2)^-1/2 Mb, T^-1 = Nb diag(d2)^-1/2, Mb Nb = diag(d2)), where
    ``d2`` is g floored at tol*g_1 for the stable part and 1 for the unstable part (T has factors
    g^-1/2: the product form Mb, Nb keeps tiny HSVs from blowing up the balanced eigenvectors)."""

    T: np.ndarray
    Tinv: np.ndarray
    g: np.ndarray
    Mb: np.ndarray
    Nb: np.ndarray
    d2: np.ndarray
    n_stable: int


def _unstable(lam: np.ndarray, offset: float) -> np.ndarray:
    return lam.real >= -offset * np.maximum(1.0, np.abs(lam.imag))


def balanced_realization(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    *,
    g_unstable: str | float = "error",
    offset: float = 1e-8,
    tol: float = 1e-14,
) -> Balanced:
    """Square-root balanced realisation (3.9)-(3.11): T Wc T^T = T^-T Wo T^-1 = diag(g).

    Unstable or marginal modes (Re(s) >= -offset*max(1, |Im s|)) raise a ValueError naming
    them unless ``g_unstable`` is a positive float: then, as MATLAB ``balreal`` / VFlexP, the stable
    part is split off by an ordered real Schur form and a Sylvester block-diagonalisation,
    balanced, and the unstable part appended unchanged with HSV ``g_unstable`` (1e6 in VFlexP).
    HSVs below tol*g_1 are floored for the division by sqrt(g) only, with a warning."""
    A, B, C = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B, C))
    n = A.shape[0]
    lam = np.linalg.eigvals(A)
    bad = _unstable(lam, offset)
    if bad.any():
        if isinstance(g_unstable, str) or not 0 < g_unstable < np.inf:
            raise ValueError(
                f"the Gramians need an asymptotically stable A; unstable or marginal "
                f"eigenvalues: {np.sort_complex(lam[bad])}. Remove integrator invariances "
                f"(e.g. choose a reference angle) or pass g_unstable=1e6 (VFlexP)."
            )
        warnings.warn(
            f"{bad.sum()} unstable/marginal modes given HSV {g_unstable:g}: the relevance is "
            "only approximate and dominated by them",
            stacklevel=2,
        )
        S, Z, ns = schur(A, output="real", sort=lambda re, im: re < -offset * max(1.0, abs(im)))
        X = solve_sylvester(S[:ns, :ns], -S[ns:, ns:], -S[:ns, ns:])
        F = np.eye(n)
        F[:ns, ns:] = X  # x = Z F z block-diagonalises A
        Finv = np.eye(n)
        Finv[:ns, ns:] = -X
        Bz, Cz = Finv @ Z.T @ B, C @ Z @ F
        Mb1, Nb1, g1 = _sqrt_balance(S[:ns, :ns], Bz[:ns], Cz[:, :ns])
        Mb = block_diag(Mb1, np.eye(n - ns)) @ Finv @ Z.T
        Nb = Z @ F @ block_diag(Nb1, np.eye(n - ns))
        g, ones = np.concatenate([g1, np.full(n - ns, float(g_unstable))]), np.ones(n - ns)
    else:
        (Mb, Nb, g1), ns, ones = _sqrt_balance(A, B, C), n, np.ones(0)
        g = g1
    floor = tol * g1[0] if ns else 0.0
    if np.any(g1 < floor):
        warnings.warn(
            f"{np.sum(g1 < floor)} Hankel singular values below tol*g_1 = {floor:.1e} were floored "
            "(non-minimal or numerically negligible states)",
            stacklevel=2,
        )
    kept = g1[g1 >= floor]
    if kept.size > 1 and np.any(-np.diff(kept) / kept[:-1] < HSV_GAP_WARN):
        warnings.warn("repeated Hankel singular values: the balanced basis (and P_bar) is not unique", stacklevel=2)
    d2 = np.concatenate([np.maximum(g1, floor), ones])
    r = np.sqrt(d2)
    return Balanced(Mb / r[:, None], Nb / r, g, Mb, Nb, d2, ns)


def hankel_singular_values(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Hankel singular values g_j = sqrt(lambda_j(Wc Wo)) of a stable system, descending (3.11)."""
    return _sqrt_balance(*(np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B, C)))[2]


@dataclass(frozen=True)
class RelevanceResult:
    """Result of :func:`relevance`. Per state (order of ``names``): ``rc_max`` (3.15, max = 1, the
    thesis tables), ``rc_sum`` (sum = 1, VFlexP), ``rx_hat`` (3.14). Per mode (order of
    ``modal.lam``): ``r_lambda_hat`` (3.12) and ``r_lambda`` (3.13). ``hsv`` and the balanced
    realisation (Ab, Bb, Cb, Db, T, Tinv) with its participation ``Pbar`` (None for
    method='rel_approx'). ``flagged_modes``: indices of modes found uncontrollable or
    unobservable (scaled modal controllability or observability below MINIMAL_TOL)."""

    names: list[str]
    rc_max: np.ndarray
    rc_sum: np.ndarray
    rx_hat: np.ndarray
    r_lambda: np.ndarray
    r_lambda_hat: np.ndarray
    modal: ModalResult
    normalisation: str
    flagged_modes: np.ndarray
    hsv: np.ndarray | None = None
    Ab: np.ndarray | None = None
    Bb: np.ndarray | None = None
    Cb: np.ndarray | None = None
    Db: np.ndarray | None = None
    T: np.ndarray | None = None
    Tinv: np.ndarray | None = None
    Pbar: np.ndarray | None = None

    @property
    def rc(self) -> np.ndarray:
        """The RC under the requested normalisation."""
        return self.rc_max if self.normalisation == "max" else self.rc_sum

    def ranking(self) -> list[tuple[str, float]]:
        """States sorted by descending RC, as (name, rc)."""
        return [(self.names[j], float(self.rc[j])) for j in np.argsort(-self.rc, kind="stable")]

    def grouped(self, groups: Mapping[str, str], how: str = "sum") -> dict[str, float]:
        """RC aggregated per element (``groups[state name] -> element``; unmapped states form their
        own group) by ``how`` = 'sum' or 'max' (thesis Figs. 3.16, 3.18), largest first."""
        agg = {"sum": np.add, "max": np.maximum}[how]
        out: dict[str, float] = {}
        for name, rc in zip(self.names, self.rc):
            key = groups.get(name, name)
            out[key] = float(agg(out[key], rc)) if key in out else float(rc)
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def relevance(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    D: np.ndarray | None = None,
    names: Sequence[str] | None = None,
    normalisation: str = "max",
    *,
    method: str = "rel",
    g_unstable: str | float = "error",
    nonminimal: str = "zero",
    tol: float = 1e-14,
) -> RelevanceResult:
    """Relevance coefficient of every state (§3.3, (3.12)-(3.15)).

    method='rel' ("Rel."): R_hat_lambda = g^T P_bar (3.12) with P_bar the participation (3.6) of the
    balanced system, computed with V_bar = T V and W_bar = W T^-1 (the same mode order by
    construction, no second eigen-solve to match) in the product form of ``Balanced``;
    method='rel_approx' ("Rel. ap."): R_hat_lambda = -1/Re(lambda).
    Then R_lambda = R_hat_lambda / max (3.13), R_hat_x = P R_lambda (3.14), R_x = R_hat_x / max
    or / sum (3.15). ``nonminimal='zero'`` sets R_hat_lambda = 0 for modes whose scaled modal
    controllability |w_i^T B|/(|w_i||B|) or observability |C v_i|/(|C||v_i|) is below 1e-10
    (our choice: their balanced participation is round-off noise); 'raw' keeps the computed value.
    D has no effect on the RC (it enters neither the Gramians nor the modes)."""
    if normalisation not in ("max", "sum"):
        raise ValueError("normalisation must be 'max' or 'sum'")
    A, B, C = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B, C))
    m = modes(A, names)
    V, W = m.V, m.W
    ctrb = np.linalg.norm(W @ B, axis=1) / (np.linalg.norm(W, axis=1) * np.linalg.norm(B, 2))
    obsv = np.linalg.norm(C @ V, axis=0) / (np.linalg.norm(V, axis=0) * np.linalg.norm(C, 2))
    flagged = np.flatnonzero((ctrb < MINIMAL_TOL) | (obsv < MINIMAL_TOL))
    bal_fields = {}
    if method == "rel":
        bal = balanced_realization(A, B, C, g_unstable=g_unstable, tol=tol)
        Mraw = np.abs(bal.Mb @ V) * np.abs(W @ bal.Nb).T / bal.d2[:, None]
        tot = Mraw.sum(axis=0)  # 0 for a mode exactly outside the balanced subspace (non-minimal)
        Pbar = np.divide(Mraw, tot, out=np.zeros_like(Mraw), where=tot > 0)
        rl_hat = bal.g @ Pbar
        if nonminimal == "zero":
            rl_hat[flagged] = 0.0
        bal_fields = {
            "hsv": bal.g,
            "Ab": bal.T @ A @ bal.Tinv,
            "Bb": bal.T @ B,
            "Cb": C @ bal.Tinv,
            "Db": None if D is None else np.atleast_2d(np.asarray(D, dtype=float)),
            "T": bal.T,
            "Tinv": bal.Tinv,
            "Pbar": Pbar,
        }
    elif method == "rel_approx":
        if np.any(m.lam.real >= 0):
            raise ValueError(f"'rel_approx' needs Re(lambda) < 0; offending eigenvalues: {m.lam[m.lam.real >= 0]}")
        rl_hat = -1.0 / m.lam.real
    else:
        raise ValueError("method must be 'rel' or 'rel_approx'")
    r_lambda = rl_hat / rl_hat.max()
    rx_hat = m.P @ r_lambda
    return RelevanceResult(
        m.names,
        rx_hat / rx_hat.max(),
        rx_hat / rx_hat.sum(),
        rx_hat,
        r_lambda,
        rl_hat,
        m,
        normalisation,
        flagged,
        **bal_fields,
    )


def eig_order(modal: ModalResult) -> np.ndarray:
    """The "Eig." state order x3 of thesis Tables 3.3-3.4 (our reconstruction: the thesis gives no
    algorithm): modes by
    descending time constant -1/Re(lambda); each takes the not-yet-assigned state with the largest
    participation. Returns, per state, its 1-based position in that order (1 = kept first)."""
    rank = np.zeros(len(modal.lam), dtype=int)
    free = np.ones(len(modal.lam), dtype=bool)
    for pos, i in enumerate(np.argsort(-modal.lam.real, kind="stable"), start=1):
        j = int(np.argmax(np.where(free, modal.P[:, i], -1.0)))
        rank[j], free[j] = pos, False
    return rank


def relevance_on_subspace(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    N: np.ndarray,
    D: np.ndarray | None = None,
    names: Sequence[str] | None = None,
    **kw: Any,
) -> RelevanceResult:
    """Relevance of the original states of a system whose motion lives on range(N).

    ``N`` (n x r, orthonormal columns) spans an A-invariant subspace holding range(A) and range(B):
    e.g. the states that satisfy KCL at buses joined only by inductors, where the projected network
    has constant linear invariants (zero eigenvalues no input excites). The Gramians, the balanced
    realisation and the eigenvalue relevance are those of (N^T A N, N^T B, C N); the participation
    of the original states uses the eigenvectors mapped back, V_x = N V, W_x = W N^T (3.6), so
    R_x (3.14)-(3.15) is reported per original state."""
    r = relevance(N.T @ A @ N, N.T @ B, C @ N, D, **kw)
    Vx, Wx = N @ r.modal.V, r.modal.W @ N.T
    P = participation(Vx, Wx)
    rx_hat = P @ r.r_lambda
    names = list(names) if names is not None else [f"x{j + 1}" for j in range(A.shape[0])]
    modal = ModalResult(r.modal.lam, Vx, Wx, P, names, r.modal.cond)
    return dataclasses.replace(
        r, names=names, rc_max=rx_hat / rx_hat.max(), rc_sum=rx_hat / rx_hat.sum(), rx_hat=rx_hat, modal=modal
    )
