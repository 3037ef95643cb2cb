"""The DSO of the distributed black start (dso/plan.py, thesis Section 6.3 and Table 6.3): the plan
in scripted and event-driven modes, requested / acknowledged / refused switch operations with lost
replies, grants and denials with reasons, the end of restoration, and a DSO restarted mid-plan that
resumes from the feeder's switch states (offline and on the harness with the protocol agents)."""

import dataclasses
from typing import NamedTuple

import pytest

from gridswarm.agents.blackstart_messages import (
    BlackStart,
    ConnectDeny,
    ConnectGrant,
    ConnectRequest,
    Ready,
    StepDone,
)
from gridswarm.app.blackstart_harness import Harness, HarnessConfig
from gridswarm.dso.feeder import Feeder
from gridswarm.dso.plan import TABLE_6_3, Dso, DsoParams, DsoState, OpState, Plan, PlanStep
from gridswarm.scenario import load_scenario

DT = 0.05


class Reply(NamedTuple):
    op_id: int
    switch: str
    ok: bool
    reason: str


class Plant:
    """A switching service: idempotent per op_id and per state; hooks to lose replies or refuse."""

    def __init__(self, closed=None, lose=(), refuse=None):
        self.closed = dict.fromkeys(TABLE_6_3.switches, False) | (closed or {})
        self.lose, self.refuse = set(lose), refuse
        self.done: dict[int, Reply] = {}
        self.operations: list[tuple[float, str]] = []
        self.requests: list = []

    def __call__(self, t, reqs):
        out = []
        for r in reqs:
            self.requests.append((t, r))
            if r.op_id in self.done:
                rep = self.done[r.op_id]
            elif self.refuse is not None and (why := self.refuse(r)):
                rep = Reply(r.op_id, r.switch, False, why)
            else:
                if not self.closed[r.switch]:
                    self.closed[r.switch] = True
                    self.operations.append((t, r.switch))
                rep = self.done[r.op_id] = Reply(r.op_id, r.switch, True, "")
            if (r.op_id, r.attempt) not in self.lose:
                out.append(rep)
        return out


def drive(dso, plant, t_end, inbox=None, report_states=True, t0=0.0):
    """Step the DSO every DT; the plant answers at the next period. ``inbox``: t -> messages."""
    inbox, log, replies = dict(inbox or {}), [], []
    k0, k1 = int(round(t0 / DT)), int(round(t_end / DT))
    for k in range(k0, k1 + 1):
        t = k * DT
        msgs = [m for tt in [tt for tt in inbox if tt <= t + 1e-9] for m in inbox.pop(tt)]
        out = dso.step(t, msgs, dict(plant.closed) if report_states else None, replies)
        replies = plant(t, out.requests)
        log.append((t, out))
    return log


def sent(log, cls):
    return [(t, m) for t, out in log for m in out.to_leader if isinstance(m, cls)]


def first_requests(plant):
    seen = {}
    for t, r in plant.requests:
        seen.setdefault(r.switch, t)
    return seen


@pytest.fixture(scope="module")
def feeder(ieee69):
    return Feeder.from_system(ieee69.system, TABLE_6_3.switches)


def make(feeder, **kw):
    return Dso(TABLE_6_3, feeder, DsoParams(**kw), leader=1, session=7)


def test_scripted_plan_follows_table_6_3(feeder):
    dso, plant = make(feeder, poll_s=1e3), Plant()  # no leader here: no D5, so no repeats either
    log = drive(dso, plant, 210.0)
    assert first_requests(plant) == pytest.approx(
        {"10-11": 0.0, "20-21": 0.0, "30-31": 50.0, "40-41": 80.0, "8-51": 150.0, "60-61": 200.0}
    )
    assert sorted(s for _, s in plant.operations) == sorted(TABLE_6_3.switches)
    assert all(r.close for _, r in plant.requests)  # never an opening
    d1 = sent(log, BlackStart)
    assert len(d1) == 1 and d1[0][0] == pytest.approx(0.05)  # after both initial switches are acknowledged
    assert [(round(t, 2), m.step) for t, m in sent(log, StepDone)] == [(50.05, 1), (80.05, 2), (150.05, 3), (200.05, 4)]
    assert all(o.state == OpState.ACKNOWLEDGED for o in dso.ops.values())


def test_a_lost_reply_is_retried_with_the_same_op_and_never_operates_twice(feeder):
    # without switch states: the same op_id again after op_timeout_s; the plant answers without operating
    dso, plant = make(feeder, op_timeout_s=1.0), Plant(lose={(7_000_001, 1)})
    drive(dso, plant, 5.0, report_states=False)
    again = [(t, r) for t, r in plant.requests if r.switch == "10-11"]
    assert [(round(t, 2), r.op_id, r.attempt) for t, r in again] == [(0.0, 7_000_001, 1), (1.0, 7_000_001, 2)]
    assert [s for _, s in plant.operations].count("10-11") == 1 and dso.cur == 1
    # with switch states: the closed switch is seen and nothing is sent again
    dso, plant = make(feeder, op_timeout_s=1.0), Plant(lose={(7_000_001, 1)})
    drive(dso, plant, 5.0)
    assert [r.switch for _, r in plant.requests].count("10-11") == 1
    assert dso.ops[7_000_001].state == OpState.ACKNOWLEDGED


def test_a_refused_switch_is_retried_then_blocks_the_plan(feeder):
    n = {"30-31": 0}

    def refuse_twice(r):
        if r.switch == "30-31" and n["30-31"] < 2:
            n["30-31"] += 1
            return "interlocked by protection"
        return ""

    dso, plant = make(feeder, retry_s=2.0), Plant(refuse=refuse_twice)
    drive(dso, plant, 60.0)
    tries = [(round(t, 2), r.op_id) for t, r in plant.requests if r.switch == "30-31"]
    assert [t for t, _ in tries] == [50.0, 52.05, 54.1] and len({op for _, op in tries}) == 3
    assert dso.closed["30-31"] and dso.state == DsoState.WAITING
    dso, plant = (
        make(feeder, retry_s=2.0, max_attempts=3),
        Plant(refuse=lambda r: "locked" if r.switch == "30-31" else ""),
    )
    log = drive(dso, plant, 100.0)
    assert dso.state == DsoState.BLOCKED and "30-31 refused 3 times (last: locked)" in dso.blocked_reason
    assert not [r for t, r in plant.requests if r.switch == "40-41"]  # the plan stops there
    assert any("refused: locked" in n for _, out in log for n in out.notes)


def test_a_restarted_dso_resumes_from_the_switch_states(feeder):
    closed = {"10-11": True, "20-21": True, "30-31": True, "40-41": True}
    dso, plant = make(feeder), Plant(closed=closed)
    log = drive(dso, plant, 210.0, t0=100.0)
    assert dso.resumed and dso.cur == 5
    first = log[0][1].to_leader
    assert [type(m) for m in first] == [BlackStart, StepDone] and first[1].step == 2  # the leader reports again
    assert first_requests(plant) == pytest.approx({"8-51": 150.0, "60-61": 200.0})  # never a closed one
    assert [s for _, s in plant.operations] == ["8-51", "60-61"]


def test_a_partly_done_step_closes_only_what_is_open(feeder):
    dso, plant = make(feeder), Plant(closed={"10-11": True})
    drive(dso, plant, 1.0)
    assert [r.switch for _, r in plant.requests] == ["20-21"] and not dso.resumed


def req(t, seq, dg):
    return ConnectRequest(t, seq, dg, 1.0)


def answers(log):
    out = sent(log, ConnectGrant) + sent(log, ConnectDeny)
    return [(m.dg, type(m).__name__, getattr(m, "reason", "")) for _, m in out]


def test_event_driven_grants_and_denials_with_reasons(feeder):
    dso, plant = make(feeder, mode="events"), Plant()
    log = drive(
        dso,
        plant,
        3.0,
        inbox={1.0: [req(1.0, 1, 4)], 1.5: [req(1.5, 2, 9)], 2.0: [req(2.0, 3, 2)], 2.5: [req(2.5, 3, 2)]},
    )
    got = sorted(answers(log), key=lambda a: a[0])
    assert got == [
        (2, "ConnectGrant", ""),
        (2, "ConnectGrant", ""),
        (4, "ConnectDeny", "PCC not energised"),
        (9, "ConnectDeny", "not in the plan"),
    ]
    grants = sent(log, ConnectGrant)
    assert grants[0][1].seq == grants[1][1].seq  # the repeated request got the same answer
    log = drive(dso, plant, 6.0, inbox={3.5: [Ready(3.5, 4, 0, (1, 2))], 4.0: [req(4.0, 5, 2)]}, t0=3.05)
    assert answers(log) == [(2, "ConnectDeny", "already connected")]


def test_event_driven_steps_wait_for_ready_the_gap_and_the_interlock(feeder):
    dso, plant = make(feeder, mode="events", min_gap_s=5.0, sync_timeout_s=60.0), Plant()
    inbox = {
        1.0: [Ready(1.0, 1, -1, (1,))],  # stale: before D1 reached the leader
        2.0: [Ready(2.0, 2, 0, (1,))],  # ready after step 0: step 1 at the 5 s gap
        6.0: [req(6.0, 3, 4)],  # DG4 granted: the interlock holds step 2
        9.0: [Ready(9.0, 4, 1, (1, 4))],
    }  # DG4 connected: step 2, five seconds after step 1
    drive(dso, plant, 20.0, inbox=inbox)
    t = first_requests(plant)
    # the gap counts from the previous step's completion (acknowledged one period after the request)
    assert t["30-31"] == pytest.approx(0.05 + 5.0) and t["40-41"] == pytest.approx(5.1 + 5.0)
    assert "8-51" not in t  # no D5 after step 2
    assert dso.ready_step == 1


def test_the_interlock_is_released_when_a_granted_dg_never_reports(feeder):
    dso, plant = make(feeder, mode="events", min_gap_s=0.0, sync_timeout_s=10.0, poll_s=100.0), Plant()
    drive(dso, plant, 30.0, inbox={1.0: [Ready(1.0, 1, 0, (1,)), req(1.0, 2, 2)]})
    # D5 then D2 in the same period: DG2 synchronises, so step 1 waits until its grant times out
    assert first_requests(plant)["30-31"] == pytest.approx(1.0 + 10.0 + DT)
    assert any("did not report within 10 s" in n for _, n in dso.log)


def test_end_of_restoration_and_the_quiet_timeout(feeder):
    everyone = tuple(range(1, 8))
    dso, plant = make(feeder), Plant()
    drive(dso, plant, 201.0, inbox={201.0: [Ready(201.0, 9, 4, everyone)]})
    assert dso.ended and dso.not_restored == ()
    dso, plant = make(feeder, end_quiet_s=30.0), Plant()
    log = drive(dso, plant, 240.0, inbox={201.0: [Ready(201.0, 9, 4, everyone[:-1])]})
    ended = next(t for t, out in log if out.ended)
    assert ended == pytest.approx(231.0) and dso.not_restored == (7,)


def test_no_report_after_a_step_sends_it_again(feeder):
    dso, plant = make(feeder, mode="events", poll_s=10.0), Plant()
    log = drive(dso, plant, 25.0)
    assert [round(t, 2) for t, _ in sent(log, BlackStart)] == [0.05, 10.05, 20.05]


def test_plan_validation(feeder):
    with pytest.raises(KeyError, match="10-99"):
        Dso(Plan((PlanStep(("10-99",), 0.0),)), feeder)
    with pytest.raises(ValueError, match="mode"):
        DsoParams(mode="fast")


# ----------------------------------------------------------------------------------------------
# With the protocol agents on the offline harness (Section 6.4 case study)


@pytest.fixture(scope="module")
def case():
    return load_scenario("blackstart_ieee69")


def test_a_dso_restarted_mid_plan_resumes_and_the_restoration_finishes(case):
    bs = case.blackstart
    # at 100 s between two steps; at 150.1 s while 8-51 is requested but not yet operated (0.2 s plant)
    r = Harness.from_settings(bs, case.system, HarnessConfig(dso_restarts=(100.0, 150.1), plant_delay_s=0.2)).run()
    assert r.connection_order() == [1, 2, 3, 4, 5, 6, 7] and r.spanning_tree()
    assert dict(r.switch_operations) == dict.fromkeys(TABLE_6_3.switches, 1)  # never twice
    assert r.dso.resumed and r.dso.ended
    assert any("reply for unknown op" in n for _, n in r.dso.log)  # the first instance's late reply


def test_an_event_driven_dso_restarted_mid_plan_continues_from_the_feeder(case):
    bs = case.blackstart
    ev = dataclasses.replace(bs, dso=dataclasses.replace(bs.dso, mode="events"))
    r = Harness.from_settings(ev, case.system, HarnessConfig(dso_restarts=(40.0,))).run()
    assert r.connection_order() == [1, 2, 3, 4, 5, 6, 7] and r.dso.ended
    assert dict(r.switch_operations) == dict.fromkeys(TABLE_6_3.switches, 1)
    resumed = next(n for _, n in r.dso.log if n.startswith("resumed"))
    assert "steps 0..1 already done" in resumed or "steps 0..2 already done" in resumed
