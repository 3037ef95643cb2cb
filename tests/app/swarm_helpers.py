"""Helpers of the end-to-end tests that start a real swarm: launching a run, reading its MCAP by
key, acting on a running swarm at a sim time, comparing a run with the in-process reference."""

import threading
import time
from pathlib import Path

from gridswarm.app.launcher import Launcher
from gridswarm.app.runstate import live_runs
from gridswarm.bridge import messages as M
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.recorder import read_messages
from gridswarm.bridge.session import open_session
from gridswarm.errors import RunError
from gridswarm.scenario import SCENARIO_DIR, load_scenario

DETERMINISTIC = ("/plant/meas/", "/plant/cmd/", "/agent/", "/link/", "/bridge/tick/", "/plant/profile")


def launch(path, **kw):
    return Launcher(load_scenario(path), progress=False, **kw).run()


def messages(path):
    """Deterministic channels of a run, by key relative to gs/<run>/."""
    out = {}
    for topic, _, _, d in read_messages(path):
        if any(k in topic for k in DETERMINISTIC) and "/events/" not in topic:
            out.setdefault("/" + topic.split("/", 2)[2], []).append(d)
    return out


def when_running(t_sim: float, action):
    """Once the plant's clock passes t_sim [s], call action(session, keys, run info)."""
    while not live_runs():
        time.sleep(0.05)
    cur = live_runs()[0]
    keys = Keys(cur["run"])
    seen = threading.Event()

    def on_clock(s):
        try:
            if M.decode(M.Clock, s.payload.to_bytes()).t >= t_sim:
                seen.set()
        except M.BadMessage:
            pass

    z = open_as(cur, "operator")
    with z:
        sub = z.declare_subscriber(keys.clock, on_clock)
        if seen.wait(120):
            action(z, keys, cur)
        sub.undeclare()


def open_as(cur: dict, principal: str):
    """A session with the credentials of ``principal`` in the run ``cur`` (a live_runs() entry)."""
    path = Path(cur["out"]) / ".zenoh" / "deploy" / "clients" / f"{principal}.json5"
    for _ in range(200):  # the router may not be up yet
        try:
            return open_session(cur["endpoint"], path=path)
        except RunError:
            time.sleep(0.1)
    raise RunError(f"cannot reach run {cur['run']} as {principal}")


def assert_equal_to_reference(rows: dict, ref) -> int:
    """Every recorded measurement and applied set point equals the reference's, bit for bit;
    returns how many measurements were compared."""
    got = {(d["dg"], d["seq"]): d for topic, ds in rows.items() if "/plant/meas/" in topic for d in ds}
    sp = {(d["dg"], d["seq"]): d for topic, ds in rows.items() if "/plant/cmd/" in topic for d in ds}
    n = 0
    for period, sps in zip(ref.meas, ref.setpoints):
        for m in period:
            d = got[(m.dg, m.seq)]
            assert (d["freq"], d["p_f"], d["q_f"], d["v"], d["w_star"], d["e_star"]) == (
                m.freq,
                m.p_f,
                m.q_f,
                m.v,
                m.w_star,
                m.e_star,
            ), (m.dg, m.seq)
            if m.dg in sps:
                s = sps[m.dg]
                assert (sp[(m.dg, m.seq)]["omega_star"], sp[(m.dg, m.seq)]["e_star"]) == (s.omega_star, s.e_star)
            n += 1
    return n


# The case study's first two steps, with faster timings (ramp, hold windows, synchronisation) so
# that two followers connect within 11 s.
FAST = f"""extends = "{SCENARIO_DIR / "blackstart_ieee69.toml"}"
[run]
duration = 11.0
[blackstart]
t_ramp_s = 1.0
t_join_s = 0.5
t_reply_s = 0.5
dgs = ["DG1", "DG2", "DG3", "DG4"]
[blackstart.steady]
a_v = 1e3
a_w = 1e5
tau_s = 0.3
hold_s = 0.3
after_event_s = 0.3
[blackstart.sync]
k_p_w = 4.0
k_i_w = 4.0
tau_sync_s = 0.2
t_start_ramp_s = 0.2
[[blackstart.step]]
label = "initial segment"
switches = ["10-11", "20-21"]
t = 0.0
[[blackstart.step]]
switches = ["30-31"]
t = {{step1}}
"""


def fast(tmp_path, step1=6.0, extra=""):
    path = tmp_path / "bs.toml"
    path.write_text(FAST.format(step1=step1) + extra)
    return load_scenario(path)


def assert_messages_match_schemas(path) -> dict[str, int]:
    """Every message of the MCAP ``path`` valid against its channel's JSON Schema (``jsonschema``,
    the dialect the schema names), every channel with an object schema; messages per schema name."""
    import json

    import jsonschema
    from mcap.reader import make_reader

    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        validators = {}
        for sid, schema in summary.schemas.items():
            doc = json.loads(schema.data)
            assert doc.get("type") == "object" and "$ref" not in doc, f"{schema.name}: not an object schema"
            cls = jsonschema.validators.validator_for(doc)
            cls.check_schema(doc)
            validators[sid] = cls(doc)
        for channel in summary.channels.values():
            assert channel.schema_id in validators, f"{channel.topic}: no schema"
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            errors = list(validators[channel.schema_id].iter_errors(json.loads(msg.data)))
            assert not errors, f"{channel.topic} at log time {msg.log_time}: {errors[0].message}"
            counts[schema.name] = counts.get(schema.name, 0) + 1
    return counts
