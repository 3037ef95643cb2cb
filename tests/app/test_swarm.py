"""The swarm end to end: real processes over real Zenoh on loopback (no mocked middleware)."""

import json
import os
import signal
import subprocess
import threading

import numpy as np
import pytest
from swarm_helpers import assert_equal_to_reference, launch, messages, open_as, when_running

from gridswarm.app.reference import Outage, run_reference
from gridswarm.bridge import messages as M
from gridswarm.bridge.recorder import read_messages
from gridswarm.plant.events import Breaker
from gridswarm.scenario import SCENARIO_DIR, load_scenario

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def scenario(tmp_path, name="s", extra=""):
    path = tmp_path / f"{name}.toml"
    path.write_text(f'''extends = "{SCENARIO_DIR / "default.toml"}"
[links]
delay_s = 0.02
jitter_s = 0.005
loss = 0.2
[[links.event]]
t = 0.3
op = "cut"
edges = ["DG2-DG3"]
[[links.event]]
t = 0.45
op = "restore"
edges = ["DG2-DG3"]
[run]
duration = 0.6
step = 1e-4
solver = "emt"
[[events]]
t = 0.25
kind = "breaker"
target = "L1"
closed = true
{extra}''')
    return path


def _inject_garbage(z, keys, cur):
    """Malformed payloads on keys the processes listen to, each from the principal that may write it."""
    for principal, key in (
        ("agent-DG1", keys.cmd("DG1")),
        ("agent-DG2", keys.agent_out("DG2")),
        ("plant", keys.meas("DG3")),
        ("plant", keys.clock),
    ):
        with open_as(cur, principal) as s:
            s.put(key, b'{"not": "a valid message"')


@pytest.fixture(scope="module")
def lockstep_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("swarm")
    path = scenario(tmp)
    th = threading.Thread(target=when_running, args=(0.2, _inject_garbage), daemon=True)
    th.start()
    a = launch(str(path), seed=7, out=tmp / "a")
    th.join(10)
    b = launch(str(path), seed=7, out=tmp / "b")
    return path, a, b, tmp


def test_lockstep_over_zenoh_equals_the_in_process_reference(lockstep_runs):
    path, a, _, tmp = lockstep_runs
    ref = run_reference(load_scenario(path), 0.6, seed=7)
    assert all(len(sps) == 7 for sps in ref.setpoints)
    assert assert_equal_to_reference(messages(tmp / "a" / "run.mcap"), ref) == 7 * 60
    # the malformed payloads were counted and ignored, not applied
    events = [d for topic, _, _, d in read_messages(tmp / "a" / "run.mcap") if "/events/" in topic]
    ignored = {e["source"] for e in events if e["text"].startswith("ignored: ")}
    assert {"plant/plant", "bridge/bridge", "agent/DG3"} <= ignored
    assert a["completed"] and a["refused_setpoints"] == 0
    ref_links = {(ln.src, ln.dst): ln for ln in ref.links}
    for ln in a["links"]:
        r = ref_links[(ln["src"], ln["dst"])]
        assert (ln["sent"], ln["dropped"]) == (r.sent, r.dropped)
        cut = 15 if ln["src"] == "DG2" and ln["dst"] == "DG3" else 0  # [[links.event]] cut 0.3-0.45 s
        assert cut <= ln["dropped"] and 0.1 < (ln["dropped"] - cut * 0.8) / ln["sent"] < 0.35


def test_same_seed_gives_the_same_mcap_contents(lockstep_runs):
    _, _, _, tmp = lockstep_runs
    ma, mb = messages(tmp / "a" / "run.mcap"), messages(tmp / "b" / "run.mcap")
    assert set(ma) == set(mb)
    for topic in ma:
        key = "seq" if ma[topic] and "seq" in ma[topic][0] else "t"
        rows_a = sorted(ma[topic], key=lambda d: (d.get(key, 0), json.dumps(d, sort_keys=True)))
        rows_b = sorted(mb[topic], key=lambda d: (d.get(key, 0), json.dumps(d, sort_keys=True)))
        assert rows_a == rows_b, topic


def test_replay_matches_the_mcap(lockstep_runs):
    from gridswarm.app.replay import read_rrd_scalars, replay

    _, _, _, tmp = lockstep_runs
    rrd = replay(tmp / "a" / "run.mcap", tmp / "a" / "run.rrd", pu=True)  # as on the wire (default: Hz)
    rows = sorted(
        (d["t"], d["freq"])
        for topic, ds in messages(tmp / "a" / "run.mcap").items()
        if topic.endswith("/plant/meas/DG3")
        for d in ds
    )
    t, v = read_rrd_scalars(rrd, "dg/DG3/frequency")
    np.testing.assert_allclose(t, [r[0] for r in rows], rtol=0, atol=1e-9)  # Rerun keeps ns durations
    assert np.array_equal(np.asarray(v), [r[1] for r in rows])


def test_a_cut_recording_reads_up_to_the_cut(lockstep_runs, tmp_path):
    """A file cut anywhere (a killed recorder, a full disk) reads without error up to the cut."""
    whole = lockstep_runs[3] / "a" / "run.mcap"
    data = whole.read_bytes()
    total = sum(1 for _ in read_messages(whole))
    counts = []
    for cut in [8, 24, 45, 66, 200] + list(np.linspace(1000, len(data) - 1, 25).astype(int)):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(data[:cut])
        counts.append(sum(1 for _ in read_messages(part)))
    assert counts == sorted(counts) and 0 < counts[-1] <= total


def _kill_and_open_a_breaker(dg: str, box: dict):
    def action(z, keys, cur):
        pid = int(subprocess.check_output(["pgrep", "-f", "--", f"--dg {dg} --run {cur['run']}"]).split()[0])
        os.kill(pid, signal.SIGKILL)
        box["killed"] = True
        reply = list(z.get(keys.breaker, payload=M.encode(M.BreakerCommand("60-61", closed=False)), timeout=10))
        box["breaker"] = M.decode(M.Reply, reply[0].ok.payload.to_bytes())

    return action


def test_kill_9_of_an_agent_mid_run(tmp_path):
    """Ring graph: killing DG4 leaves it connected. The plant holds DG4's last set point, the others
    keep answering, DG4's out-neighbours drop it in the same period, the breaker query is
    acknowledged, and the MCAP is readable to the end. Lockstep stays deterministic through both
    faults: the reference, told the periods the run recorded them at, reproduces every measurement."""
    path = scenario(tmp_path, extra='[secondary]\ngraph = "ring"\n')
    box: dict = {}
    th = threading.Thread(target=when_running, args=(0.2, _kill_and_open_a_breaker("DG4", box)), daemon=True)
    th.start()
    res = launch(str(path), seed=1, out=tmp_path / "run", duration=1.5)
    th.join(30)
    assert box.get("killed")
    assert box["breaker"].ok and "60-61 opened" in box["breaker"].text
    assert res["sim_s"] == pytest.approx(1.5)
    rows = messages(tmp_path / "run" / "run.mcap")
    events = [d for topic, _, _, d in read_messages(tmp_path / "run" / "run.mcap") if "/events/" in topic]
    assert any(e["text"] == "agent DG4 left" for e in events)
    # the periods at which the run recorded the faults (the kill lands a few periods after 0.2 s)
    seqs = lambda suffix: [d["seq"] for topic, ds in rows.items() if topic.endswith(suffix) for d in ds]
    noticed = min(d["seq"] for topic, ds in rows.items() if "/bridge/tick/" in topic for d in ds if "DG4" in d["dead"])
    outage = Outage(max(seqs("/agent/DG4/out")), max(seqs("/plant/cmd/DG4")), noticed)
    assert 20 <= outage.last_setpoint <= outage.last_step < noticed < 130
    dg4 = sorted((d["seq"], d["w_star"]) for topic, ds in rows.items() if topic.endswith("/plant/meas/DG4") for d in ds)
    held = [w for seq, w in dg4 if seq > outage.last_setpoint]
    assert len(held) >= 20 and np.ptp(held) == 0.0
    assert max(seqs("/plant/cmd/DG5")) == 149  # the others kept answering to the end
    ts = load_scenario(path).swarm.plant.period_s
    dropped = {e["source"]: e["t"] for e in events if e["text"] == "in-neighbour DG4 left the consensus sums"}
    assert dropped == {"agent/DG3": noticed * ts, "agent/DG5": noticed * ts}  # DG4's out-neighbours on the ring
    opened = [e["t"] for e in events if e["source"] == "plant/plant" and "60-61 opened" in e["text"]]
    ref = run_reference(
        load_scenario(path),
        1.5,
        seed=1,
        outages={"DG4": outage},
        operations=[(round(opened[0] / ts), Breaker("60-61", closed=False))],
    )
    assert assert_equal_to_reference(rows, ref) == 7 * 150


def test_realtime_run_agrees_with_lockstep(tmp_path):
    """Realtime at scale 1: report RTF, deadline misses and CPU shares; same trajectory as lockstep
    within the one-period computation lag of a real-time controller."""
    path = scenario(tmp_path, extra="")
    res = launch(str(path), mode="realtime", scale=1.0, seed=7, out=tmp_path / "rt", duration=2.0)
    ref = run_reference(load_scenario(path), 2.0, seed=7)
    print(json.dumps({k: res[k] for k in ("wall_s", "deadline_misses", "cpu_share")}, indent=1))
    rt = {}
    for topic, ds in messages(tmp_path / "rt" / "run.mcap").items():
        if "/plant/meas/" in topic:
            for d in ds:
                rt[(d["dg"], d["seq"])] = d
    ls = np.array([[m.freq for m in ms] for ms in ref.meas])
    got = np.array([[rt[(m.dg, m.seq)]["freq"] for m in ms] for ms in ref.meas])
    exc = np.max(np.abs(ls - 1.0))
    assert np.max(np.abs(got - ls)) < 0.1 * exc  # measured: 2.4 % of the excursion on the default run
    assert res["deadline_misses"] <= 0.25 * len(ref.meas)  # measured about 5 % (short Zenoh stalls)


DISPATCH = """
[dispatch]
costs = [
  {name = "DG1", c_a = 0.5, c_b = 2.0, c_c = 0.0, p_min_mw = 0.0, p_max_mw = 2.0},
  {name = "DG2", c_a = 0.6, c_b = 2.1, c_c = 0.0, p_min_mw = 0.0, p_max_mw = 2.0},
  {name = "DG3", c_a = 0.8, c_b = 2.2, c_c = 0.0, p_min_mw = 0.0, p_max_mw = 2.0},
  {name = "DG4", c_a = 0.7, c_b = 2.05, c_c = 0.0, p_min_mw = 0.0, p_max_mw = 2.0},
  {name = "DG5", c_a = 1.0, c_b = 2.3, c_c = 0.0, p_min_mw = 0.0, p_max_mw = 2.0},
  {name = "DG6", c_a = 0.9, c_b = 2.15, c_c = 0.0, p_min_mw = 0.0, p_max_mw = 2.0},
  {name = "DG7", c_a = 0.55, c_b = 2.25, c_c = 0.0, p_min_mw = 0.0, p_max_mw = 2.0},
]
graph = "ring"
gamma = 0.2
period_s = 1.5
retransmit_s = 0.02

[links]
delay_s = 0.01
loss = 0.05

[run]
duration = 3.0
step = 1e-4
solver = "emt"
"""


def test_dispatch_over_zenoh_equals_the_reference_through_loss(tmp_path):
    """The economic dispatch and the incremental secondary as agents over the bridge, with 5 %
    loss on every link: lost dispatch messages are sent again, the runs complete, and lockstep
    equals the in-process reference message for message."""
    path = tmp_path / "ed.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / "default.toml"}"\n{DISPATCH}')
    res = launch(str(path), seed=3, out=tmp_path / "run")
    ref = run_reference(load_scenario(path), 3.0, seed=3)
    rows = messages(tmp_path / "run" / "run.mcap")
    assert assert_equal_to_reference(rows, ref) == 7 * 300
    status = [d for topic, _, _, d in read_messages(tmp_path / "run" / "run.mcap") if topic.endswith("/dispatch")]
    assert sorted((s["src"], s["t"], s["run"], s["k"], s["p_mw"], s["lam_v"]) for s in status) == sorted(
        (s.src, s.t, s.run, s.k, s.p_mw, s.lam_v) for s in ref.status
    )
    d = res["dispatch"]
    assert d["runs"] == 2 and d["messages"] > 0
    first = [s for s in ref.status if s.run == 0 and s.done]
    assert len(first) == 7 and all(s.converged for s in first)
    free = [s for s in first if s.sat == 0]
    assert free and max(abs(s.lam_v - free[0].lam_v) for s in free) < 1e-4  # consensus on lambda
    from gridswarm.app.replay import read_rrd_scalars, replay

    rrd = replay(tmp_path / "run" / "run.mcap")
    t, lam = read_rrd_scalars(rrd, "dispatch/lambda_v/DG3")
    assert len(t) > 10 and abs(lam[-1] - first[0].lam_v) < 1e-3
    _, cost = read_rrd_scalars(rrd, "dispatch/cost/operating_point")
    _, best = read_rrd_scalars(rrd, "dispatch/cost/optimal")
    assert len(cost) == len(best) > 10 and np.all(np.asarray(cost) >= np.asarray(best) - 1e-9)


def test_agents_hosted_together_equal_the_reference(tmp_path):
    """Seven agents in one process, each its own session and identity: the wire is unchanged, so
    lockstep still equals the in-process reference bit for bit."""
    path = scenario(tmp_path)
    res = launch(str(path), seed=3, out=tmp_path / "run", agents_per_process=7)
    assert res["completed"] and set(res["roles"]) >= {"agents-DG1-DG7"}
    ref = run_reference(load_scenario(path), 0.6, seed=3)
    assert assert_equal_to_reference(messages(tmp_path / "run" / "run.mcap"), ref) == 7 * 60


def test_a_run_whose_router_port_is_taken_moves_to_another(tmp_path):
    """Two runs starting at the same moment on one host may pick the same free port: here something
    else listens on the port the run picked before its router starts. The router cannot listen
    there, so the run moves to another free port, its own router listening there with the run's
    new credentials (the launcher's session gets in), not the other's."""
    import socket

    from gridswarm.app.deploy import _host_port
    from gridswarm.app.launcher import Launcher, listens
    from gridswarm.bridge.session import open_session

    launcher = Launcher(load_scenario("ch4_two_dg"), "lockstep", duration=0.1, out=tmp_path / "run", progress=False)
    picked = _host_port(launcher.dep.listen)[2]
    try:
        with socket.socket() as squatter:
            squatter.bind(("127.0.0.1", picked))
            squatter.listen()
            launcher.start_router()
            (router,) = launcher.children
            port = _host_port(launcher.endpoint)[2]
            assert port != picked and listens(router.proc.pid, port)
            with open_session(launcher.endpoint, path=launcher.dep.client_config("launcher")) as z:
                assert str(z.zid())
    finally:
        launcher.stop_all(clean=False)
