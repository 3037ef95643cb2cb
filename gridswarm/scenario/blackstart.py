"""The [blackstart] section: the distributed black start of thesis Chapter 6 (docs/blackstart.md).

    [blackstart]
    leader = "DG1"            # the black-start DG (default: the first converter); agent IDs follow [gfr] names
    protocol = "hardened"     # or "literal" (Algorithms 2-3 as printed, races included)
    permission = "explicit"   # or "implicit"; default: explicit for hardened, implicit for literal
    leader_invite = 3         # the leader's "follow me": message type 3 or 1
    mode = "scripted"         # DSO: "scripted" (step times) or "events" (D5, min_gap_s, interlock)
    min_gap_s = 5.0           # events: minimum time between two grid actions [s]
    graph = "ring"            # available communications (Fig. 6.3): "ring", "chain" or ["DG1-DG2", ...]
    delay_s = 0.1             # per DG-DG hop [s] (Section 6.3: 100 ms)
    dso_delay_s = 0.1         # DSO <-> leader [s]
    v_powered_pu = 0.5        # a follower's communications work above this PCC voltage [pu]
    capacity_pu = 1.0         # available capacity C_i [pu of S_base]: one number or { DG2 = 0.8, ... }
    dgs = ["DG1", ...]        # the DGs the plan expects to connect (default: all)
    t_ramp_s = 5.0            # leader voltage ramp [s]
    t_rb_s = 1.0              # H2 re-broadcast period [s]
    t_reply_s = 1.0           # H5 round timeout [s]
    t_join_s = 2.0            # wait after a newcomer / grid action before a round [s]
    t_branch_s = 5.0          # H8 adoption of a long orphan; false: never
    t_token_s = 30.0          # H9 the leader takes the token back [s]
    t_dso_retry_s = 2.0       # the leader repeats an unanswered D2 [s]

    [blackstart.steady]       # (6.1): a_v, a_w [1/pu^2], tau_s, hold_s, after_event_s [s], spread (bool)
    [blackstart.sync]         # (6.4)-(6.6): k_p_w, k_i_w, k_p_v, k_i_v, eps_v_pu, eps_theta_deg,
                              #   tau_sync_s, t_start_ramp_s
    [blackstart.dso]          # op_timeout_s, max_attempts, retry_s, sync_timeout_s, poll_s, end_quiet_s

    [[blackstart.step]]       # the plan, in order; step 0 energises the leader's segment, then D1
    switches = ["10-11", "20-21"]
    t = 0.0                   # [s], required in scripted mode
    label = "initial segment"

Every plan switch is a line of [network] (named "from-to") and is open after the blackout; the
plant must start dark with these lines open. Every mistake raises ScenarioError with file and line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from gridswarm.agents.blackstart import BlackStartAgent, ProtocolParams
from gridswarm.agents.blackstart_detectors import SteadyParams, SyncCheckParams
from gridswarm.agents.graph import parse_edges
from gridswarm.dso.feeder import Feeder
from gridswarm.dso.plan import Dso, DsoParams, Plan, PlanStep
from gridswarm.scenario.source import Source, Table

SEC = "blackstart"
_KEYS = {
    "leader",
    "protocol",
    "permission",
    "leader_invite",
    "mode",
    "min_gap_s",
    "graph",
    "delay_s",
    "dso_delay_s",
    "v_powered_pu",
    "capacity_pu",
    "dgs",
    "t_ramp_s",
    "t_rb_s",
    "t_reply_s",
    "t_join_s",
    "t_branch_s",
    "t_token_s",
    "t_dso_retry_s",
    "steady",
    "sync",
    "dso",
    "step",
}
_STEADY = {"a_v", "a_w", "tau_s", "hold_s", "after_event_s", "spread"}
_SYNC = {"k_p_w", "k_i_w", "k_p_v", "k_i_v", "eps_v_pu", "eps_theta_deg", "tau_sync_s", "t_start_ramp_s"}
_DSO = {"op_timeout_s", "max_attempts", "retry_s", "sync_timeout_s", "poll_s", "end_quiet_s"}
_STEP = {"switches", "t", "label"}


@dataclass(frozen=True)
class BlackStartSettings:
    """Everything the DG agents, the DSO and the offline harness need for Chapter 6."""

    agents: tuple[str, ...]  # converter names; agent ID = position + 1
    leader: str
    protocol: ProtocolParams
    plan: Plan
    dso: DsoParams
    links: tuple[tuple[str, str], ...]  # available communication links (two-way), Fig. 6.3
    delay_s: float = 0.1  # per DG-DG hop [s]
    dso_delay_s: float = 0.1  # DSO <-> leader [s]
    capacity_pu: dict[str, float] = field(default_factory=dict)  # C_i [pu of S_base]

    def id(self, name: str) -> int:
        return self.agents.index(name) + 1

    @property
    def leader_id(self) -> int:
        return self.id(self.leader)

    def edge_ids(self) -> tuple[tuple[int, int], ...]:
        return tuple((self.id(a), self.id(b)) for a, b in self.links)

    def neighbours(self, name: str) -> tuple[int, ...]:
        """IDs of ``name``'s neighbours in the available-communication graph."""
        i = self.id(name)
        return tuple(sorted({b for a, b in self.edge_ids() if a == i} | {a for a, b in self.edge_ids() if b == i}))

    def make_agent(self, name: str) -> BlackStartAgent:
        """The protocol agent of converter ``name`` (what the agent process constructs)."""
        return BlackStartAgent(
            self.id(name),
            self.agents,
            self.neighbours(name),
            self.protocol,
            self.leader_id,
            self.capacity_pu.get(name, 1.0),
        )

    def feeder(self, system) -> Feeder:
        """The switch topology of ``system`` after the blackout (every plan switch open)."""
        return Feeder.from_system(system, self.plan.switches)

    def make_dso(self, system, session: int | None = None) -> Dso:
        """The DSO (what the DSO process constructs); ``session`` distinguishes restarted instances."""
        return Dso(self.plan, self.feeder(system), self.dso, self.leader_id, session)


def _links(sec: Table, agents: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    graph = sec.raw.get("graph", "ring")
    n = len(agents)
    if graph == "ring":
        pairs = [(agents[i], agents[(i + 1) % n]) for i in range(n)] if n > 2 else list(zip(agents, agents[1:]))
    elif graph == "chain":
        pairs = list(zip(agents, agents[1:]))
    elif isinstance(graph, list):
        if any(isinstance(e, str) and "->" in e for e in graph):
            raise sec.err("graph: available links work both ways; write 'A-B', not 'A->B'", "graph")
        try:
            directed = parse_edges(graph, agents)
        except ValueError as exc:
            raise sec.err(f"graph: {exc}", "graph") from None
        pairs = []
        for a, b in directed:
            if (b, a) not in pairs and (a, b) not in pairs:
                pairs.append((a, b))
    else:
        raise sec.err(f"graph must be 'ring', 'chain' or a list of links 'A-B', got {graph!r}", "graph")
    return tuple(pairs)


def _connected(pairs, agents, leader) -> list[str]:
    """Agents the available graph does not join to the leader."""
    seen, todo = {leader}, [leader]
    while todo:
        a = todo.pop()
        for x, y in pairs:
            for u, v in ((x, y), (y, x)):
                if u == a and v not in seen:
                    seen.add(v)
                    todo.append(v)
    return [a for a in agents if a not in seen]


def _steps(src: Source, raw, mode: str) -> tuple[PlanStep, ...]:
    if not isinstance(raw, list) or not raw or not all(isinstance(s, dict) for s in raw):
        raise src.err(
            "the plan needs at least one [[blackstart.step]] (an array of tables)",
            SEC,
            "step" if isinstance(raw, list) or raw is not None else None,
        )
    out, last_t, seen = [], -math.inf, {}
    for i, s in enumerate(raw):
        sec = Table(src, s, "blackstart.step", _STEP, i)
        sw = s.get("switches", [])
        if not isinstance(sw, list) or not all(isinstance(x, str) for x in sw):
            raise sec.err(f'switches must be a list of line names such as "10-11", got {sw!r}', "switches")
        for x in sw:
            if x in seen:
                raise sec.err(f"switch {x!r} is already closed by step {seen[x]}", "switches")
            seen[x] = i
        t = sec.num("t", None, lo=0)
        if mode == "scripted":
            if t is None:
                raise sec.err("a scripted plan needs the time t [s] of every step", None)
            if t < last_t:
                raise sec.err(f"steps must be in time order: t = {t:g} s comes after {last_t:g} s", "t")
            last_t = t
        label = s.get("label", "")
        if not isinstance(label, str):
            raise sec.err(f"label must be a string, got {label!r}", "label")
        out.append(PlanStep(tuple(sw), t, label))
    return tuple(out)


def parse_blackstart(src: Source, raw: dict, agents: tuple[str, ...], system=None) -> BlackStartSettings | None:  # noqa: C901
    """The [blackstart] section of a scenario whose grid-forming converters are ``agents`` (None
    without one). With ``system`` (the case's electrical system) the plan's switches are checked
    against its lines, and every planned DG must be energised by the end of the plan."""
    if SEC not in raw:
        return None
    bs = raw[SEC]
    if not agents:
        raise src.err("the black start needs grid-forming converters ([gfr])", SEC)
    sec = Table(src, bs, SEC, _KEYS)
    leader = bs.get("leader", agents[0])
    if leader not in agents:
        raise sec.err(f"leader {leader!r} is not a converter of the case (known: {', '.join(agents)})", "leader")
    protocol = sec.choice("protocol", "hardened", ("hardened", "literal"))
    permission = sec.choice("permission", "", ("", "explicit", "implicit"))
    invite = bs.get("leader_invite", 3)
    if invite not in (1, 3) or isinstance(invite, bool):
        raise sec.err(
            f'leader_invite must be 1 or 3 (the message type of the leader\'s "follow me"), got {invite!r}',
            "leader_invite",
        )
    mode = sec.choice("mode", "scripted", ("scripted", "events"))
    links = _links(sec, agents)
    cut = _connected(links, agents, leader)
    if cut:
        raise sec.err(
            f"the available communication graph does not join {', '.join(cut)} to the leader {leader}", "graph"
        )
    cap = bs.get("capacity_pu", 1.0)
    if isinstance(cap, dict):
        for k, v in cap.items():
            if k not in agents:
                raise sec.err(f"capacity_pu: {k!r} is not a converter of the case", "capacity_pu")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise sec.err(f"capacity_pu: {k} must be a number >= 0, got {v!r}", "capacity_pu")
        capacity = {a: float(cap.get(a, 1.0)) for a in agents}
    else:
        capacity = {a: sec.num("capacity_pu", 1.0, lo=0) for a in agents}
    dgs = bs.get("dgs", list(agents))
    if not isinstance(dgs, list) or not all(isinstance(d, str) and d in agents for d in dgs):
        raise sec.err(f"dgs must be a list of converters of the case, got {dgs!r}", "dgs")
    branch = bs.get("t_branch_s", 5.0)
    if branch is False:
        t_branch = None
    elif branch is True:
        raise sec.err("t_branch_s must be a time [s] or false (never adopt a second follower)", "t_branch_s")
    else:
        t_branch = sec.num("t_branch_s", 5.0, lo=0)
    st = Table(src, bs.get("steady", {}), "blackstart.steady", _STEADY, parent=(SEC, "steady"))
    steady = SteadyParams(
        a_v=st.pos("a_v", SteadyParams.a_v),
        a_w=st.pos("a_w", SteadyParams.a_w),
        tau_s=st.pos("tau_s", SteadyParams.tau_s),
        hold_s=st.num("hold_s", SteadyParams.hold_s, lo=0),
        after_event_s=st.num("after_event_s", SteadyParams.after_event_s, lo=0),
        spread=st.flag("spread", True),
    )
    sy = Table(src, bs.get("sync", {}), "blackstart.sync", _SYNC, parent=(SEC, "sync"))
    d = SyncCheckParams()
    sync = SyncCheckParams(
        k_p_w=sy.num("k_p_w", d.k_p_w, lo=0),
        k_i_w=sy.num("k_i_w", d.k_i_w, lo=0),
        k_p_v=sy.num("k_p_v", d.k_p_v, lo=0),
        k_i_v=sy.num("k_i_v", d.k_i_v, lo=0),
        eps_v_pu=sy.pos("eps_v_pu", d.eps_v_pu),
        eps_theta_rad=math.radians(sy.num("eps_theta_deg", math.degrees(d.eps_theta_rad), lo=0, lo_open=True, hi=180)),
        tau_sync_s=sy.num("tau_sync_s", d.tau_sync_s, lo=0),
        t_start_ramp_s=sy.num("t_start_ramp_s", d.t_start_ramp_s, lo=0),
    )
    if sync.k_p_w == 0 and sync.k_i_w == 0:
        raise sy.err("k_p_w and k_i_w are both 0: the angle would never be synchronised", "k_p_w")
    ds = Table(src, bs.get("dso", {}), "blackstart.dso", _DSO, parent=(SEC, "dso"))
    attempts = ds.raw.get("max_attempts", 3)
    if isinstance(attempts, bool) or not isinstance(attempts, int) or attempts < 1:
        raise ds.err(f"key 'max_attempts' must be an integer >= 1, got {attempts!r}", "max_attempts")
    dso = DsoParams(
        mode=mode,
        min_gap_s=sec.num("min_gap_s", DsoParams.min_gap_s, lo=0),
        op_timeout_s=ds.pos("op_timeout_s", DsoParams.op_timeout_s),
        max_attempts=attempts,
        retry_s=ds.num("retry_s", DsoParams.retry_s, lo=0),
        sync_timeout_s=ds.pos("sync_timeout_s", DsoParams.sync_timeout_s),
        poll_s=ds.pos("poll_s", DsoParams.poll_s),
        end_quiet_s=ds.num("end_quiet_s", DsoParams.end_quiet_s, lo=0),
    )
    f_hz = raw.get("bases", {}).get("f_hz", 50.0)
    params = ProtocolParams(
        protocol=protocol,
        permission=permission,
        leader_invite=invite,
        v_powered_pu=sec.num("v_powered_pu", 0.5, lo=0, lo_open=True, hi=1.5),
        omega_base=2.0 * math.pi * float(f_hz),
        t_ramp_s=sec.num("t_ramp_s", 5.0, lo=0),
        t_rb_s=sec.pos("t_rb_s", 1.0),
        t_reply_s=sec.pos("t_reply_s", 1.0),
        t_join_s=sec.num("t_join_s", 2.0, lo=0),
        t_branch_s=t_branch,
        t_token_s=sec.pos("t_token_s", 30.0),
        t_dso_retry_s=sec.pos("t_dso_retry_s", 2.0),
        steady=steady,
        sync=sync,
    )
    delay = sec.num("delay_s", 0.1, lo=0)
    if params.t_reply_s < 2 * delay:
        raise sec.err(
            f"t_reply_s ({params.t_reply_s:g} s) is shorter than a round trip (2 x {delay:g} s): every "
            "round would time out",
            "t_reply_s",
        )
    steps = _steps(src, bs.get("step"), mode)
    ids = {a: i + 1 for i, a in enumerate(agents)}
    plan = Plan(steps, tuple(ids[d] for d in dgs))
    if system is not None:
        names = set(system.net.br_names)
        for i, s in enumerate(steps):
            bad = [x for x in s.switches if x not in names]
            if bad:
                raise src.err(
                    f"switches: {', '.join(map(repr, bad))} is not a line of the network (lines are "
                    'named "from-to" as in the branch table)',
                    "blackstart.step",
                    "switches",
                    i,
                )
        feeder = Feeder.from_system(system, plan.switches)
        live = feeder.live(dict.fromkeys(plan.switches, True), [feeder.dg_bus[ids[leader]]])
        never = [d for d in dgs if feeder.dg_bus[ids[d]] not in live]
        if never:
            raise sec.err(f"the plan never energises {', '.join(never)} (list the DGs it restores in 'dgs')", "dgs")
    return BlackStartSettings(
        agents, leader, params, plan, dso, links, delay, sec.num("dso_delay_s", 0.1, lo=0), capacity
    )
