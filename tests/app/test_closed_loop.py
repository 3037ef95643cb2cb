"""The closed-loop linear model: consensus laws from agents/ around a plant, Pade links, delay sweeps."""

import numpy as np
import pytest

from gridswarm.app.closed_loop import LinearModel, closed_loop, critical_delay
from gridswarm.scenario import load_scenario, resolve_scenario


@pytest.fixture(scope="module")
def cfg():
    return load_scenario(resolve_scenario("ch3_case1")).swarm  # chain DG1 -> DG2, c_f = c_v = 100


def toy_plant(cfg):
    """States omega*_i, E*_i only; outputs freq = omega*, v = E*, P = Q = 0: the consensus laws alone."""
    names = [f"{dg}/{s}" for dg in cfg.agents for s in ("w*", "E*")]
    outs, rows = [], []
    for i, dg in enumerate(cfg.agents):
        for k, s in (("freq", 2 * i), ("v", 2 * i + 1), ("p_f", None), ("q_f", None)):
            outs.append(f"{dg}/{k}")
            rows.append(np.eye(len(names))[s] if s is not None else np.zeros(len(names)))
    return np.zeros((len(names), len(names))), np.array(rows), names, outs


def test_without_delay_the_laws_are_the_pinned_laplacian(cfg):
    A, C, names, outs = toy_plant(cfg)
    n = len(cfg.agents)
    cl = closed_loop(A, C, names, outs, cfg, np.full(n, 0.03), np.full(n, 0.03), delay_s=0.0)
    L_G = np.array([[1.0, 0.0], [-1.0, 1.0]])  # chain 1 -> 2 pinned at 1: L + G
    w = [names.index(f"{dg}/w*") for dg in cfg.agents]
    e = [names.index(f"{dg}/E*") for dg in cfg.agents]
    np.testing.assert_allclose(cl.A[np.ix_(w, w)], -cfg.secondary.c_f * L_G)
    # E*: pinned on |v| (the leader), follower on n_Q Q only (B = 1, beta = 0): no v coupling
    np.testing.assert_allclose(cl.A[np.ix_(e, e)], -cfg.secondary.c_v * np.diag([1.0, 0.0]))


def test_pade_links_add_their_poles(cfg):
    A, C, names, outs = toy_plant(cfg)
    n = len(cfg.agents)
    T = 0.01
    cl = closed_loop(A, C, names, outs, cfg, np.full(n, 0.03), np.full(n, 0.03), delay_s=T)
    assert cl.A.shape[0] == len(names) + 3 * 3  # omega, m_P P, n_Q Q over the one link (beta = 0)
    lam = np.sort_complex(np.linalg.eigvals(cl.A))
    for p in (-4.6444 / T, (-3.6778 + 3.5088j) / T):
        assert np.min(np.abs(lam - p)) < 1e-3 * abs(p)
    # the chain's omega* modes (-c_f twice, delay-independent) and the leader's E* (-c_v); the follower's
    # E* integrates n_Q Q only, which this toy plant holds at zero
    assert cfg.secondary.c_f == cfg.secondary.c_v
    assert np.sum(np.abs(lam + cfg.secondary.c_f) < 1e-3) == 3 and np.sum(np.abs(lam) < 1e-9) == 1


def test_reference_inputs_drive_the_leader_only(cfg):
    A, C, names, outs = toy_plant(cfg)
    n = len(cfg.agents)
    cl = closed_loop(A, C, names, outs, cfg, np.full(n, 0.03), np.full(n, 0.03), delay_s=0.0, references=True)
    assert cl.input_names == ["omega_ref", "v_ref"]
    b = {name: cl.B[k] for k, name in enumerate(cl.state_names)}
    np.testing.assert_allclose(b["DG1/w*"], [cfg.secondary.c_f, 0.0])
    np.testing.assert_allclose(b["DG1/E*"], [0.0, cfg.secondary.c_v])
    np.testing.assert_allclose(b["DG2/w*"], 0.0)


def test_critical_delay_is_found_by_sweep_and_bisection():
    def build(T):  # a mode crossing the imaginary axis at T = 0.2 s
        return LinearModel(
            np.array([[5.0 * T - 1.0]]), np.zeros((1, 0)), np.zeros((0, 1)), np.zeros((0, 0)), ["x"], [], []
        )

    assert critical_delay(build, np.arange(0.0, 0.5, 0.05)) == pytest.approx(0.2, abs=2e-4)
    assert critical_delay(build, np.arange(0.0, 0.15, 0.05)) is None
