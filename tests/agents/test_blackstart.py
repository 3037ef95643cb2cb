"""The distributed black start of thesis Chapter 6 (agents/blackstart.py and its parts beside it):
the end-of-transient test (6.1), the synchronisation PIs and closing check (6.4)-(6.6), the protocol
agent in its literal and hardened modes, and whole restorations of the 69-bus case study on the
offline harness (gridswarm/app/blackstart_harness.py, Section 6.4:
Table 6.3, the ring of Fig. 6.3, 100 ms links) including the literal protocol's orphan race, lost
messages and a DG that dies; and the [blackstart] section's errors."""

import dataclasses
import math
import random

import pytest

from gridswarm.agents.blackstart import BlackStartAgent, Measurement, Phase, ProtocolParams
from gridswarm.agents.blackstart_detectors import SteadyParams, SteadyStateDetector, SyncCheckParams, SyncController
from gridswarm.agents.blackstart_messages import (
    Announce,
    BlackStart,
    ControlData,
    FollowMe,
    IFollow,
    LeaderFollowMe,
    Reject,
    StartupData,
    StartupOrder,
    StartupRequest,
)
from gridswarm.app.blackstart_harness import Harness, HarnessConfig
from gridswarm.scenario import SCENARIO_DIR, ScenarioError, load_scenario

NAMES = tuple(f"DG{i}" for i in range(1, 8))
LIVE = Measurement(v_pcc=1.0, omega=1.0)
DARK = Measurement(v_pcc=0.0)


@pytest.fixture(scope="module")
def case():
    return load_scenario("blackstart_ieee69")


def settings(case, **protocol):
    bs = case.blackstart
    return dataclasses.replace(bs, protocol=dataclasses.replace(bs.protocol, **protocol)) if protocol else bs


def run(case, bs=None, **cfg):
    bs = bs or case.blackstart
    cfg = HarnessConfig(delay_s=bs.delay_s, dso_delay_s=bs.dso_delay_s, **cfg)
    return Harness.from_settings(bs, case.system, cfg).run()


def sent_by(r, label):
    return {i: a.sent.get(label, 0) for i, a in r.agents.items()}


# ----------------------------------------------------------------------------------------------
# (6.1) end of transient


def feed(det, f, t_end, dt=0.01):
    out = []
    for k in range(int(round(t_end / dt)) + 1):
        t = k * dt
        v, w = f(t)
        out.append((t, det.update(t, v, w)))
    return out


def first_steady(trace):
    return next((t for t, s in trace if s), None)


def test_steady_state_needs_the_look_back_and_the_hold_after_a_step():
    det = SteadyStateDetector(SteadyParams(tau_s=1.0, hold_s=1.0, after_event_s=0.0))
    trace = feed(det, lambda t: (0.9 if t < 3.0 else 1.0, 1.0), 8.0)
    # steady at first (constant), lost at the 0.1 pu step, back tau + hold = 2 s after it
    assert any(s for t, s in trace if t < 3.0)
    assert not any(s for t, s in trace if 3.0 <= t < 5.0 - 0.011)
    assert first_steady([(t, s) for t, s in trace if t >= 3.0]) == pytest.approx(5.0, abs=0.011)


@pytest.mark.parametrize("dv, steady", [(0.009, True), (0.011, False)])
def test_steady_state_tolerance_is_one_over_sqrt_a(dv, steady):
    """A_v = 1e4: a permanent 0.009 pu step passes (psi = 0.81), 0.011 pu fails until it is a second old."""
    det = SteadyStateDetector(SteadyParams(a_v=1e4, tau_s=1.0, hold_s=0.5, after_event_s=0.0, spread=False))
    trace = feed(det, lambda t: (1.0 + (dv if t >= 2.0 else 0.0), 1.0), 3.2)
    assert all(s for t, s in trace if 2.0 <= t <= 2.9) is steady


@pytest.mark.parametrize("spread", [False, True])
def test_an_oscillation_with_the_look_back_period_fools_only_the_two_point_test(spread):
    """v = 1 + 0.05 sin(2 pi t / tau): v(t) - v(t - tau) = 0, so (6.1) alone says steady."""
    det = SteadyStateDetector(SteadyParams(tau_s=1.0, hold_s=1.0, after_event_s=0.0, spread=spread))
    trace = feed(det, lambda t: (1.0 + 0.05 * math.sin(2 * math.pi * t), 1.0), 6.0)
    assert det.psi < 1e-6
    assert any(s for _, s in trace) is not spread


def test_no_steady_state_right_after_a_switching_event():
    det = SteadyStateDetector(SteadyParams(after_event_s=1.0))
    feed(det, lambda t: (1.0, 1.0), 5.0)
    assert det.steady
    det.event(5.0)
    assert not det.update(5.5, 1.0, 1.0) and det.update(6.0, 1.0, 1.0)


# ----------------------------------------------------------------------------------------------
# (6.4)-(6.6) synchronisation


def sync_loop(theta0, p=None, dt=0.01, t_end=30.0, omega_b=2 * math.pi * 50):
    """An ideal converter: own angle = integral of the (6.4) term, own voltage = v_ref + (6.5) term."""
    sc = SyncController(p or SyncCheckParams(), omega_b)
    v_grid, v_ref = 0.97, 1.0
    sc.start(v_grid, v_ref)
    th, f = theta0, []
    for k in range(int(t_end / dt)):
        t = k * dt
        st = sc.update(t, dt, v_grid, 0.0, v_ref + sc.x_v if k == 0 else f[-1][2], th)
        f.append((t, 50.0 * (1 + st.d_omega), v_ref + st.d_v, st))
        if st.ready:
            return sc, f
        th += omega_b * st.d_omega * dt
    return sc, f


def test_synchronisation_closes_within_the_thresholds_and_gives_the_1_hz_excursion():
    sc, f = sync_loop(-3.0)
    st = f[-1][3]
    assert st.ready and abs(st.theta_err) < math.radians(2.0) and abs(st.v_err) < 0.01
    assert st.held_s >= 0.5 - 1e-9
    # K_P,sync = 2 (rad/s)/rad on a 3 rad error: a 6 rad/s = 0.95 Hz peak (Fig. 6.4's "above 51 Hz" near pi)
    assert max(x[1] for x in f) == pytest.approx(50.0 + 2.0 * 3.0 / (2 * math.pi), abs=0.01)
    assert 3.0 < f[-1][0] < 15.0
    d_w, d_v = sc.transfer()
    assert abs(d_w) < 1e-3 and d_v == pytest.approx(0.97 - 1.0, abs=1e-3)  # bumpless: the integrators carry it
    assert not sc.active


def test_the_sync_check_restarts_when_an_inequality_breaks():
    p = SyncCheckParams(tau_sync_s=0.5)
    sc = SyncController(p, 2 * math.pi * 50)
    sc.start(1.0, 1.0)
    good, bad = 0.0, 0.1  # rad
    angles = [good] * 30 + [bad] + [good] * 60  # 0.3 s good, one sample out, then good again
    ready_at = None
    for k, th in enumerate(angles):
        st = sc.update(k * 0.01, 0.01, 1.0, 0.0, 1.0, th)
        if st.ready and ready_at is None:
            ready_at = k * 0.01
    assert sc.restarts == 1 and ready_at == pytest.approx(0.31 + 0.5, abs=1e-9)


def test_the_thesis_slip_bound_is_half_the_mean_slip_that_6_6_allows():
    p = SyncCheckParams(eps_theta_rad=math.radians(2.0), tau_sync_s=0.5)
    assert p.slip_bound_rad_s == pytest.approx(0.0698, abs=1e-4)
    assert p.mean_slip_bound_rad_s == pytest.approx(2 * 0.0698, abs=2e-4)


# ----------------------------------------------------------------------------------------------
# The agent, message by message


def agent(i, mode="hardened", nbrs=None, **kw):
    nbrs = nbrs if nbrs is not None else {(i - 2) % 7 + 1, i % 7 + 1}
    return BlackStartAgent(i, NAMES, nbrs, ProtocolParams(protocol=mode, **kw), leader=1)


def msg(cls, src, dst, seq=1, t=0.0, **kw):
    return cls(src, dst, src, seq, t, **kw)


def announce(src, orphan_s=0.0, rooted=False):
    return msg(Announce, src, 0, capacity_pu=1.0, candidate=True, rooted=rooted, orphan_s=orphan_s)


def labels(out):
    return [(m.LABEL, m.dst) for m in out.send]


def test_link_up_rule_a_follower_is_powered_above_half_a_pu_the_leader_always():
    a = agent(2)
    assert not a.step(0.0, Measurement(v_pcc=0.5)).send and a.phase == Phase.UNPOWERED
    out = a.step(0.1, Measurement(v_pcc=0.5001), links_up=[1, 3])
    assert a.powered and a.phase == Phase.IDLE and labels(out) == [("0b", 0)]
    lead = agent(1)
    assert lead.powered and lead.phase == Phase.IDLE  # before D1: its own supply runs the communications


def test_literal_mutual_follow_me_orphans_both_and_nobody_broadcasts_again():
    """The race of Algorithms 2-3: DG2 and DG3 energised together invite each other (type 1), each
    accepts (type 2), each rejects the other's confirmation (type 5), both end with following = 0."""
    a2, a3 = agent(2, "literal"), agent(3, "literal")
    o2, o3 = a2.step(0.0, LIVE, (), [3]), a3.step(0.0, LIVE, (), [2])  # powered: both broadcast
    seen = []
    for t in (0.1, 0.2, 0.3, 0.4):  # both directions at once, 100 ms per hop
        o2, o3 = a2.step(t, LIVE, o3.send, [3]), a3.step(t, LIVE, o2.send, [2])
        seen.append(labels(o2))
    assert seen[:3] == [[("1", 3)], [("2", 3)], [("5", 3)]]
    assert (a2.following, a3.following) == (0, 0)
    quiet = [a2.step(0.5 + 0.1 * k, LIVE, (), [3]).send for k in range(50)]
    assert not any(quiet)  # Algorithm 2 never re-broadcasts
    assert a2.sent == a3.sent == {"0b": 1, "1": 1, "2": 1, "5": 1}


def test_hardened_an_unattached_dg_does_not_invite_and_re_broadcasts_every_t_rb():
    a3 = agent(3)
    a3.step(0.0, LIVE, links_up=[2])
    out = a3.step(0.1, LIVE, [announce(2)], [2])
    assert not out.send  # H1: not rooted
    bcast = [t for t in (0.1 * k for k in range(2, 40)) if any(m.LABEL == "0b" for m in a3.step(t, LIVE, (), [2]).send)]
    assert bcast == pytest.approx([1.0, 2.0, 3.0], abs=1e-9)  # H2: T_rb = 1 s


def test_hardened_processes_the_leaders_invitation_first_whatever_the_delivery_order():
    """H3: with type 1 (DG3) and type 3 (leader) in one period, DG2 follows the leader."""
    for mode, expect in (("hardened", 1), ("literal", 3)):
        a2 = agent(2, mode)
        a2.step(0.0, LIVE, links_up=[1, 3])
        a2.step(0.2, LIVE, [msg(FollowMe, 3, 2), msg(LeaderFollowMe, 1, 2, seq=2)], [1, 3])
        assert a2.following == expect


def test_rooted_is_passed_down_by_the_acceptor_and_unconfirmed_attachments_expire():
    lead, a2 = agent(1), agent(2)
    a2.step(0.0, LIVE, links_up=[1])
    inv = lead.step(0.1, LIVE, [announce(2)], [2])
    assert labels(inv) == [("3", 2)]
    conf = a2.step(0.2, LIVE, inv.send, [1])
    assert a2.following == 1 and not a2.rooted and labels(conf) == [("2", 1)]
    notice = lead.step(0.3, LIVE, conf.send, [2])
    assert lead.followers == [2] and [m.LABEL for m in notice.send] == ["0u"] and notice.send[0].rooted
    a2.step(0.4, LIVE, notice.send, [1])
    assert a2.rooted and a2.in_neighbours() == {"DG1": 1.0}
    # a second DG whose attachment is never confirmed leaves after T_reply and broadcasts again
    a3 = agent(3)
    a3.step(0.0, LIVE, links_up=[2])
    a3.step(0.1, LIVE, [msg(FollowMe, 2, 3)], [2])
    out = [a3.step(t, LIVE, (), [2]) for t in (0.5, 1.0, 1.1)]
    assert a3.following == 0 and ("4", 2) in labels(out[-1]) and ("0b", 0) in labels(out[-1])


def test_a_detachment_cascades_downstream_h4():
    a3 = agent(3)
    a3.step(0.0, LIVE, links_up=[2, 4])
    a3.step(0.1, LIVE, [msg(FollowMe, 2, 3)], [2, 4])
    a3.step(
        0.2,
        LIVE,
        [msg(ControlData, 2, 3, omega=1, mp_p=0, nq_q=0, v=1, connected=True, rooted=True, valid=True)],
        [2, 4],
    )
    a3.step(0.3, LIVE, [announce(4)], [2, 4])
    a3.step(0.5, LIVE, [msg(IFollow, 4, 3)], [2, 4])
    assert a3.rooted and a3.followers == [4]
    v0 = a3.graph_version
    out = a3.step(0.6, LIVE, [msg(Reject, 2, 3, seq=9, reason="test")], [2, 4])
    assert a3.following == 0 and a3.followers == [] and not a3.rooted and a3.graph_version > v0
    assert ("5", 4) in labels(out) and ("0b", 0) in labels(out)


def attached(cap4):
    """DG3 attached under DG2 (rooted), with DG4 (capacity ``cap4``) attached under DG3."""
    a = agent(3)
    a.step(0.0, LIVE, links_up=[2, 4])
    a.step(0.1, LIVE, [msg(FollowMe, 2, 3)], [2, 4])
    a.step(
        0.2,
        LIVE,
        [msg(ControlData, 2, 3, omega=1, mp_p=0, nq_q=0, v=1, connected=True, rooted=True, valid=True)],
        [2, 4],
    )
    a.step(0.3, LIVE, [msg(Announce, 4, 0, capacity_pu=cap4, candidate=True, rooted=False, orphan_s=0.0)], [2, 4])
    a.step(0.5, LIVE, [msg(IFollow, 4, 3)], [2, 4])
    assert a.followers == [4]
    return a


@pytest.mark.parametrize("cap4, best", [(1.0, 3), (1.5, 4), (0.5, 3)])
def test_a_start_up_round_ranks_capacity_and_breaks_ties_by_the_lowest_id(cap4, best):
    a = attached(cap4)
    out = a.step(1.0, LIVE, [msg(StartupRequest, 2, 3, seq=3, round_no=7)], [2, 4])
    (reply,) = out.send
    assert isinstance(reply, StartupData) and (reply.round_no, reply.best_id) == (7, best)
    assert reply.best_capacity_pu == max(1.0, cap4) and not reply.sender_connected


def test_start_up_orders_are_forwarded_once_down_the_chain():
    a3 = agent(3)
    a3.followers = [4]
    a3.step(0.0, LIVE, links_up=[2, 4])
    order = msg(StartupOrder, 2, 3, seq=5, target=5)
    first = a3.step(0.1, LIVE, [order], [2, 4])
    again = a3.step(0.2, LIVE, [order], [2, 4])
    assert labels(first) == [("8", 4)] and not again.send and a3.dropped["8"] == 1 and a3.forwarded["8"] == 1
    own = a3.step(0.3, LIVE, [msg(StartupOrder, 2, 3, seq=6, target=3)], [2, 4])
    assert a3.phase == Phase.SELECTED and own.actions.converter_on and not own.actions.close_contactor
    assert any(isinstance(m, StartupData) and m.round_no == 0 for m in own.send)  # "no longer a candidate"


def test_an_unconnected_dg_relays_its_in_neighbours_data_and_reports_it_for_the_secondary():
    a3 = agent(3)
    a3.followers = [4]
    a3.step(0.0, LIVE, links_up=[2, 4])
    a3.following = 2
    d = msg(
        ControlData, 2, 3, seq=42, omega=1.001, mp_p=0.02, nq_q=0.01, v=0.99, connected=True, rooted=True, valid=True
    )
    out = a3.step(0.1, LIVE, [d], [2, 4])
    (rep,) = out.reports
    assert (rep.src, rep.seq, rep.omega, rep.v) == ("DG2", 42, 1.001, 0.99)
    (relay,) = out.send
    assert (relay.dst, relay.origin, relay.omega) == (4, 2, 1.001) and a3.forwarded["0u"] == 1
    # the header speaks for the relay: DG4 must not take the unconnected DG3 for a connected one
    # (it would drop DG3 as a start-up candidate, stranding it)
    assert not relay.connected and relay.rooted == a3.rooted


def test_the_leader_black_start_forced_close_and_ramp():
    lead = agent(1)
    out = lead.step(0.0, DARK, [BlackStart(0.0, 1, 0)], [])
    assert out.actions.converter_on and out.actions.close_contactor and out.actions.forced_close
    ramp = [lead.step(t, Measurement(v_pcc=0, contactor_closed=True), (), []).actions.e_ref for t in (1.0, 2.5, 4.0)]
    assert ramp == pytest.approx([0.2, 0.5, 0.8])
    done = lead.step(5.0, Measurement(v_pcc=1, v_own=1, contactor_closed=True), (), [])
    assert done.actions.e_ref is None and done.actions.secondary_on and done.actions.pinning == 1.0
    assert lead.phase == Phase.CONNECTED


# ----------------------------------------------------------------------------------------------
# The case study on the offline harness (Section 6.4)


@pytest.fixture(scope="module")
def scripted(case):
    return run(case)


def test_case_study_connection_order_and_final_graph(scripted):
    r = scripted
    assert r.connection_order() == [1, 2, 3, 4, 5, 6, 7]
    assert r.used_graph() == [(1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 7)]  # Fig. 6.6, Table C.1
    assert r.spanning_tree() and r.dso.ended and r.dso.not_restored == ()


def test_case_study_switching_follows_table_6_3_once_each(scripted):
    r = scripted
    expect = {"10-11": 0.0, "20-21": 0.0, "30-31": 50.0, "40-41": 80.0, "8-51": 150.0, "60-61": 200.0}
    assert r.switch_times == pytest.approx(expect, abs=0.051)  # operated one harness period after the request
    assert dict(r.switch_operations) == dict.fromkeys(expect, 1)
    # sections picked up (Table C.2 loads): 2070.65, +39.5, +85.2, +44.1, +1562 kW
    assert [round(p, 2) for _, p, _ in r.energised_kw] == [2070.65, 2110.15, 2195.35, 2239.45, 3801.45]


def test_case_study_each_follower_synchronises_after_its_pcc_is_live(scripted):
    for k in range(2, 8):
        tr = scripted.dg[k]
        assert tr.powered < tr.selected < tr.sync_start < tr.connected
        assert tr.connected - tr.sync_start > 0.5  # (6.6) held for tau_sync before closing
        assert tr.f_max_hz > 50.9  # the synchronisation transient of Fig. 6.4, on the unconnected DG
    assert scripted.dg[2].powered == pytest.approx(scripted.dg[3].powered)  # energised together (A3)
    assert 200.0 < scripted.dg[7].connected < 250.0


def test_case_study_message_counts(scripted):
    """Section 5.3 of our trace: one type 3 (leader -> DG2), five type 1 (DG2..DG6 invite their
    successor), six type 2, six start-up orders plus their forwarding hops, DG7 sends no data."""
    r = scripted
    assert sent_by(r, "3") == {1: 1, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 7: 0}
    assert sent_by(r, "1") == {1: 0, 2: 1, 3: 1, 4: 1, 5: 1, 6: 1, 7: 0}
    assert sent_by(r, "2") == {1: 0, 2: 1, 3: 1, 4: 1, 5: 1, 6: 1, 7: 1}
    assert sent_by(r, "8")[1] == 6 and r.totals("sent")["8"] == 6
    # an order to DGk travels k - 1 hops (DG7 is the leader's ring neighbour: 1)
    assert r.totals("sent")["8"] + r.totals("forwarded")["8"] == 1 + 2 + 3 + 4 + 5 + 1
    assert sent_by(r, "0b") == {1: 0, 2: 1, 3: 2, 4: 1, 5: 1, 6: 1, 7: 1}  # DG3 re-broadcast once (H1, H2)
    assert r.agents[7].sent["0u"] == 0 and not r.agents[7].followers
    assert r.agents[1].sent_dso["D2"] == 6 and r.agents[1].sent_dso["D5"] == 5
    assert sum(r.lost.values()) == 0


def test_event_driven_dso_waits_for_ready_gap_and_interlock(case):
    r = run(case, dataclasses.replace(case.blackstart, dso=dataclasses.replace(case.blackstart.dso, mode="events")))
    assert r.connection_order() == [1, 2, 3, 4, 5, 6, 7] and r.dso.ended
    times = sorted(r.switch_times.values())
    assert times[2] > r.dg[3].connected  # 30-31 only after DG2 and DG3 are in (their D5)
    assert all(b - a >= 5.0 - 1e-9 for a, b in zip(times[1:], times[2:]))  # min gap
    for t in times:  # interlock: never while a DG synchronises
        assert not any(tr.sync_start is not None and tr.sync_start <= t < tr.connected for tr in r.dg.values())
    assert times[-1] < 200.0  # faster than the script


# ----------------------------------------------------------------------------------------------
# Robustness


def race(case, mode, seeds=50, **protocol):
    bs = settings(case, protocol=mode, **protocol)
    out = []
    for seed in range(seeds):
        rng = random.Random(seed)
        offsets = {i: rng.choice([0.0, 0.0, 0.05, 0.1]) for i in (2, 3)}
        r = run(case, bs, t_end=8.0, shuffle_seed=seed, power_offsets_s=offsets, stop_after_end_s=None)
        out.append(r)
    return out


def test_literal_protocol_orphan_race_over_seeded_orderings(case):
    runs = race(case, "literal")
    orphaned = [r for r in runs if r.orphans()]
    assert 5 <= len(orphaned) <= 45  # found, and not in every ordering
    assert all(set(r.orphans()) <= {2, 3} for r in orphaned)
    assert all(r.agents[2].sent["0b"] == 1 for r in runs)  # nobody re-broadcasts


def test_hardened_protocol_is_free_of_the_orphan_race(case):
    for r in race(case, "hardened", h3_order=False) + race(case, "hardened", seeds=10):
        assert not r.orphans()
        assert r.used_graph() == [(1, 2), (2, 3)]


def test_lost_protocol_messages_are_recovered(case):
    lost = set()

    def drop(m, src, dst, t):
        if m.LABEL in ("2", "0u", "6", "7", "8", "9", "10", "D5") and m.LABEL not in lost and t > 1.0:
            lost.add(m.LABEL)
            return True
        return False

    r = run(case, drop=drop)
    assert lost == {"2", "0u", "6", "7", "8", "9", "10", "D5"}
    assert r.connection_order() == [1, 2, 3, 4, 5, 6, 7] and r.spanning_tree() and r.dso.ended


def test_a_dg_that_dies_mid_restoration_the_others_finish_without_it(case):
    """DG4 (connected, holding the token) dies at 65 s: the leader takes the token back (H9), DG5-DG7
    are adopted round the ring through DG1 (H8) once 60-61 energises DG7."""
    r = run(case, die={4: 65.0})
    assert set(r.connection_order()) == {1, 2, 3, 4, 5, 6, 7} and r.dg[4].connected < 65.0
    assert r.spanning_tree() and r.dso.ended
    assert (1, 7) in r.used_graph() and (4, 5) not in r.used_graph()
    # without H8 the DGs behind the dead one never join: the rule is what lets them finish
    no_h8 = run(case, settings(case, t_branch_s=None), die={4: 65.0}, t_end=300.0)
    assert not {5, 6, 7} & set(no_h8.connection_order())


def test_a_dg_that_dies_while_synchronising_is_reported_not_restored(case):
    r = run(case, die={7: 206.0})
    assert r.connection_order() == [1, 2, 3, 4, 5, 6] and r.dso.ended and r.dso.not_restored == (7,)


# ----------------------------------------------------------------------------------------------
# [blackstart] settings


def test_settings_of_the_case_study(case):
    bs = case.blackstart
    assert bs.leader_id == 1 and bs.neighbours("DG1") == (2, 7) and bs.neighbours("DG4") == (3, 5)
    assert [s.switches for s in bs.plan.steps] == [("10-11", "20-21"), ("30-31",), ("40-41",), ("8-51",), ("60-61",)]
    assert [s.t_s for s in bs.plan.steps] == [0.0, 50.0, 80.0, 150.0, 200.0]
    assert bs.protocol.hardened and bs.protocol.explicit and bs.delay_s == 0.1 and bs.dso.mode == "scripted"
    assert load_scenario("blackstart_ieee69_events").blackstart.dso.mode == "events"
    assert settings(case, protocol="literal").protocol.explicit is False  # literal: implicit permission
    a = bs.make_agent("DG3")
    assert a.nbrs == {2, 4} and a.capacity == 1.0 and not a.is_leader


BASE = f'extends = "{SCENARIO_DIR / "blackstart_ieee69.toml"}"\n'


@pytest.mark.parametrize(
    "text, line, words",
    [
        ('[blackstart]\nleader = "DG9"\n', 4, ["leader 'DG9'"]),
        ('[blackstart]\nprotocol = "sloppy"\n', 4, ["protocol", "'hardened'"]),
        ('[blackstart]\nmode = "fast"\n', 4, ["mode"]),
        ("[blackstart]\nleader_invite = 2\n", 4, ["leader_invite must be 1 or 3"]),
        ('[blackstart]\ngraph = ["DG1-DG2", "DG2->DG3"]\n', 4, ["both ways"]),
        ('[blackstart]\ngraph = ["DG1-DG2"]\n', 4, ["does not join DG3"]),
        ("[blackstart]\ndelay_s = -0.1\n", 4, ["delay_s", ">= 0"]),
        ("[blackstart]\nt_reply_s = 0.1\n", 4, ["shorter than a round trip"]),
        ("[blackstart]\ncapacity_pu = { DG9 = 1.0 }\n", 4, ["capacity_pu", "DG9"]),
        ("[blackstart]\nbogus = 1\n", 4, ["unknown key 'bogus'"]),
        ("[blackstart.sync]\neps_theta_deg = 0\n", 4, ["eps_theta_deg", "> 0"]),
        ('[blackstart.steady]\na_v = "big"\n', 4, ["a_v", "must be a number"]),
        ("[blackstart.dso]\nmax_attempts = 0\n", 4, ["max_attempts"]),
    ],
)
def test_bad_blackstart_settings_name_file_and_line(tmp_path, text, line, words):
    path = tmp_path / "bs.toml"
    path.write_text(BASE + "\n" + text)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}:{line}:") and all(w in msg for w in words), msg


@pytest.mark.parametrize(
    "step, words",
    [
        ('switches = ["10-12"]\nt = 250.0\n', ["'10-12' is not a line"]),
        ('switches = ["30-31"]\nt = 0.0\n', ["already closed by step"]),
        ('switches = ["99-100"]\n', ["needs the time t"]),
    ],
)
def test_bad_plan_steps_name_the_step_line(tmp_path, step, words):
    """A sixth step appended to Table 6.3 (TOML arrays of tables in an extending file replace the base's:
    write all six)."""
    steps = "".join(
        f'[[blackstart.step]]\nswitches = ["{s}"]\nt = {t}\n'
        for s, t in (
            ("10-11", 0.0),
            ("20-21", 0.0),
            ("30-31", 50.0),
            ("40-41", 80.0),
            ("8-51", 150.0),
            ("60-61", 200.0),
        )
    )
    path = tmp_path / "bs.toml"
    path.write_text(BASE + steps + "[[blackstart.step]]\n" + step)
    line = 1 + steps.count("\n") + 1
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert all(w in msg for w in words), msg
    assert msg.startswith(f"{path}:{line}:") or msg.startswith(f"{path}:{line + 1}:"), msg


def test_a_plan_that_never_energises_a_dg_is_refused(tmp_path):
    """Lines outside the plan keep their state from the case; with 59-60 normally open (a copy of
    Table C.2 with a 'closed' column) the plan of Table 6.3 never reaches DG7 at bus 61."""
    rows = (SCENARIO_DIR / "data" / "ieee69" / "branches.csv").read_text().splitlines()
    table = [rows[0] + ",closed"] + [r + (",false" if r.startswith("59,60,") else ",true") for r in rows[1:] if r]
    (tmp_path / "branches.csv").write_text("\n".join(table) + "\n")
    path = tmp_path / "bs.toml"
    path.write_text(BASE + '[network]\nbranches = "branches.csv"\n')
    with pytest.raises(ScenarioError, match="never energises DG7") as exc:
        load_scenario(path)
    assert str(exc.value).startswith(f"{path}:")
    path.write_text(
        BASE + '[network]\nbranches = "branches.csv"\n[blackstart]\ndgs = ["DG1", "DG2", "DG3", "DG4", "DG5", "DG6"]\n'
    )
    assert load_scenario(path).blackstart.plan.dgs == (1, 2, 3, 4, 5, 6)
