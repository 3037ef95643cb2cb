"""The swarm over TLS with the generated access control, attacked while it runs (docs/security.md).

The deployment is `gridswarm deploy`'s, written for loopback: the same function writes the shipped
docker-compose.yml and deploy/ (test_deployment.py checks they are its output). The attacker holds
agent DG2's certificate, an unknown name signed by the deployment's CA, a certificate of another CA,
or nothing. Each attack must fail as expected (dropped by the router, refused by the plant, counted
by the receiver) and the run's regulation must stay within 2x of a clean run's.
"""

import ast
import json
import subprocess
import sys
import threading
import time

import msgspec
import pytest
import zenoh

from gridswarm.app import deploy
from gridswarm.app.launcher import free_port
from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.recorder import read_messages
from gridswarm.bridge.session import open_session
from gridswarm.errors import RunError
from gridswarm.scenario import load_scenario

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

RUN, DURATION, ATTACK_AT = "sec", 6.0, 1.0  # [s] sim; the default case's load step is at 2 s
MARK = 1.0123456  # a value no genuine message carries
FLOOD = 20_000


@pytest.fixture(scope="module")
def tls(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tls")
    dep = deploy.write(load_scenario("default"), tmp, RUN, f"tls/127.0.0.1:{free_port()}", "tls")
    hosts = ["127.0.0.1", "localhost"]
    # the intruder: a certificate of the deployment's CA without a grant; foreign: another CA's
    deploy.write_certs(tmp / "certs", [*dep.principals, "router", "intruder"], hosts, tmp / "ca")
    deploy.write_certs(tmp / "foreign", ["agent-DG2", "router"], hosts, tmp / "foreign-ca")
    own = dep.client_config("agent-DG2").read_text()
    (tmp / "intruder.json5").write_text(own.replace("certs/agent-DG2.", "certs/intruder."))
    (tmp / "foreign.json5").write_text(own.replace("/certs/agent-DG2.", "/foreign/agent-DG2."))
    return dep, tmp


def start_run(dep, out):
    cmd = [sys.executable, "-m", "gridswarm", "run", "default", "--deployment", str(dep.folder)]
    cmd += ["--mode", "realtime", "--scale", "1", "--duration", str(DURATION), "--out", str(out), "--json"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def summary(proc) -> dict:
    out, _ = proc.communicate(timeout=300)
    return json.loads(out)


class Observer:
    """The operator, subscribed to the whole run: every sample it may see, by key."""

    def __init__(self, dep):
        self.keys = Keys(RUN)
        self.z = connect(dep.endpoint, dep.client_config("operator"))
        self.samples: list[tuple[str, bytes]] = []
        self.t = 0.0
        self.tokens: set[str] = set()
        self.sub = self.z.declare_subscriber(self.keys.everything, self.on_sample)
        self.alive = self.z.liveliness().declare_subscriber(self.keys.all_alive, self.on_alive, history=True)

    def on_sample(self, s):
        key, data = str(s.key_expr), s.payload.to_bytes()
        self.samples.append((key, data))
        if key == self.keys.clock:
            self.t = max(self.t, msgspec.json.decode(data).get("t", 0.0))

    def on_alive(self, s):
        self.tokens.add(str(s.key_expr))

    def newest(self, key: str, kind):
        return next(M.decode(kind, d) for k, d in reversed(self.samples) if k == key)

    def marked(self, key_part: str) -> list[bytes]:
        return [d for k, d in self.samples if key_part in k and (str(MARK).encode() in d or b"SPOOFED" in d)]

    def close(self):
        self.alive.undeclare()
        self.sub.undeclare()
        self.z.close()


def connect(endpoint, path):
    for _ in range(100):
        try:
            return open_session(endpoint, path=path)
        except RunError:
            time.sleep(0.1)  # the router may not be up yet
    raise RunError(f"cannot reach {endpoint}")


def get(z, key, msg, timeout=1.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in z.get(key, payload=M.encode(msg), timeout=timeout) if r.ok is not None]


def attack(dep, tmp, obs: Observer) -> dict:
    """The attack table, as agent DG2 and as outsiders; what each attempt got."""
    k, got = obs.keys, {}
    put = lambda z, key, data: z.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
    dg2 = dep.client_config("agent-DG2")
    with open_session(dep.endpoint, path=dg2) as z, open_session(dep.endpoint, path=dg2) as z2:
        seq = obs.newest(k.meas("DG2"), M.Meas).seq
        put(z, k.cmd("DG1"), M.encode(M.SetPoint("DG1", seq, obs.t, MARK, 1.0)))  # cross-role set point
        put(z, k.meas("DG1"), M.encode(msgspec.structs.replace(obs.newest(k.meas("DG1"), M.Meas), freq=MARK)))
        spoof = M.Consensus("DG1", seq, obs.t, MARK, 0.0, 0.0, 1.0)
        put(z, k.link("DG1", "DG3"), M.encode(M.Delivery("DG1", "DG3", 0, obs.t, obs.t, spoof)))
        put(z, k.events("plant", "plant"), M.encode(M.Event(obs.t, "plant/plant", "SPOOFED plant done")))
        put(z, k.clock, M.encode(M.Clock(seq, obs.t, time.time(), 1.0, 0, 0, done=True)))
        token = z.liveliness().declare_token(k.alive("agent", "DG9"))
        fake = [  # in a session of their own: a session's queries reach its own queryables locally
            z2.declare_queryable(key, lambda q: q.reply(q.key_expr, M.encode(M.Reply(True, "SPOOFED by agent-DG2"))))
            for key in (k.breaker, k.admin_links)
        ]
        got["breaker"] = get(z, k.breaker, M.BreakerCommand("L61", closed=False))
        got["links"] = get(z, k.admin_links, M.LinkCommand("cut"))
        got["operator_links"] = get(obs.z, k.admin_links, M.LinkCommand("show"))
        # its own keys: extreme values, a future seq, a flood of garbage
        huge = M.Consensus("DG2", seq, obs.t, 1e308, 1e308, -1e308, 1e308)
        put(z, k.agent_out("DG2"), M.encode(M.AgentOut("DG2", seq + 1, obs.t, [huge])))
        put(z, k.cmd("DG2"), M.encode(M.SetPoint("DG2", 2**70, obs.t, 1.0, 1.0)))
        for i in range(FLOOD):
            put(z, k.agent_out("DG2") if i % 2 else k.cmd("DG2"), b'{"seq": "not a message"')
        time.sleep(0.5)
        for q in fake:
            q.undeclare()
        token.undeclare()
    intruder = tmp / "intruder.json5"  # a valid certificate, no grant
    with open_session(dep.endpoint, path=intruder) as z, open_session(dep.endpoint, path=intruder) as z2:
        seen: list = []
        sub = z.declare_subscriber(k.everything, seen.append)
        put(z2, k.cmd("DG1"), M.encode(M.SetPoint("DG1", seq, obs.t, MARK, 1.0)))
        time.sleep(0.5)
        sub.undeclare()
        got["intruder_heard"] = len(seen)
    for name, endpoint, path in (
        ("foreign_ca", dep.endpoint, tmp / "foreign.json5"),
        ("plain_tcp", dep.endpoint.replace("tls/", "tcp/"), None),
    ):
        try:
            open_session(endpoint, path=path).close()
            got[name] = "connected"
        except RunError as exc:
            got[name] = str(exc)
    return got


def plant_counters(mcap) -> dict:
    """The plant's counters from its "stopped" event."""
    texts = [d["text"] for t, _, _, d in read_messages(mcap) if t.endswith("/events/plant/plant")]
    (text,) = [x for x in texts if x.startswith("stopped: ")]
    return ast.literal_eval(text.split("stopped: ", 1)[1])  # the role prints a dict literal


def test_attacks_fail_and_regulation_holds(tls, tmp_path):
    dep, tmp = tls
    clean = summary(start_run(dep, tmp_path / "clean"))
    assert clean["completed"], clean["ended_by"]

    proc = start_run(dep, tmp_path / "attacked")
    obs = Observer(dep)
    box: dict = {}
    try:
        while obs.t < ATTACK_AT and proc.poll() is None:
            time.sleep(0.05)
        th = threading.Thread(target=lambda: box.update(attack(dep, tmp, obs)))
        th.start()
        th.join(120)
        res = summary(proc)
        time.sleep(0.5)
        tokens = set(obs.tokens)
    finally:
        obs.close()
        if proc.poll() is None:
            proc.kill()

    # dropped by the router: nobody, not even the operator who hears everything, received these
    for key in ("plant/cmd/DG1", "plant/meas/DG1", "link/DG1/DG3", "events/plant", "admin", "plant/breaker"):
        assert obs.marked(key) == [], key
    clocks = [M.decode(M.Clock, d) for key, d in obs.samples if key.endswith("/plant/clock")]
    assert [c.t for c in clocks if c.done] == [pytest.approx(DURATION)]  # the plant's own last one only
    assert k_alive("agent", "DG9") not in tokens
    assert box["breaker"] == [] and box["links"] == []  # no queryable answered DG2
    assert [M.decode(M.Reply, r).ok for r in box["operator_links"]] == [True]  # the bridge only, no spoof
    assert box["intruder_heard"] == 0
    assert "cannot reach" in box["foreign_ca"] and "cannot reach" in box["plain_tcp"]
    # the run went to its end, links intact, DG2 not frozen, no extreme value delivered
    assert res["completed"] and res["sim_s"] == pytest.approx(DURATION), res["ended_by"]
    assert all(ln["delivered"] > 0 and ln["dropped"] == 0 for ln in res["links"])  # none cut
    assert plant_counters(tmp_path / "attacked" / "run.mcap")["malformed"] >= FLOOD // 2
    assert res["rejected"]["by_bridge"] == {"DG2": 1}  # the 1e308 message, not forwarded
    assert res["rejected"]["setpoints_by_dg"] == {"DG2": 1}  # the 2**70 seq only: DG2 is not frozen
    deliveries = [d for t, _, _, d in read_messages(tmp_path / "attacked" / "run.mcap") if "/link/" in t]
    assert deliveries and all(abs(d["msg"].get("omega", 1.0)) < 2.0 for d in deliveries)
    assert res["freq_error_pu"] <= 2 * clean["freq_error_pu"] + 1e-5, (res["freq_error_pu"], clean["freq_error_pu"])


def k_alive(role, ident):
    return Keys(RUN).alive(role, ident)
