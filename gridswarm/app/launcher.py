"""``gridswarm run``: start the swarm, watch it, stop it cleanly, summarise it.

Processes (each its own OS process, spawned, never forked): router, recorder, bridge, one agent
per converter, plant. The launcher waits for their liveliness tokens, shows a progress bar (sim
time, real-time factor, messages per second), stops everything on completion or Ctrl-C (Control
"stop", then SIGTERM, then SIGKILL: no orphan is left) and writes ``summary.json`` beside
``run.mcap`` in the run folder.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from gridswarm.bridge import messages as M
from gridswarm.scenario.swarm import run_config
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.session import open_session
from gridswarm.scenario import load_scenario, resolve_scenario


def current_run_file() -> Path:
    """Where ``gridswarm links`` finds the run in progress (run name, endpoint, agents)."""
    base = os.environ.get("XDG_STATE_HOME") or os.path.expanduser("~/.local/state")
    return Path(base) / "gridswarm" / "current.json"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "gridswarm", *map(str, args)]


@dataclass
class Watch:
    """What the launcher learns from the run's traffic."""

    t: float = 0.0
    rtf: float = 0.0
    misses: int = 0
    late_max: float = 0.0
    rejected: int = 0
    n_msgs: int = 0
    meas: dict = field(default_factory=dict)
    links: list = field(default_factory=list)
    alive: set = field(default_factory=set)
    done: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)


def summary(cfg, watch: Watch, mode: str, seed: int, wall: float, files: list[str]) -> dict:
    """Errors at the end of the run: frequency against omega_ref, m_P P and n_Q Q spread (the
    section 2.7 sharing rules), |v| spread, messages per link, deadline misses."""
    sec = cfg.secondary
    meas = []
    for dg in cfg.agents:
        m = watch.meas.get(dg)
        try:
            meas.append(M.decode(M.Meas, m) if isinstance(m, bytes) else m)
        except M.BadMessage:
            pass
    meas = [m for m in meas if m is not None]
    f = np.array([m.freq for m in meas])
    mpp = np.array([m.m_p * m.p for m in meas])
    nqq = np.array([m.n_q * m.q for m in meas])
    v = np.array([m.v for m in meas])
    err = lambda a: float(np.max(np.abs(a - a.mean()))) if a.size else None  # noqa: E731
    return dict(
        scenario=cfg.scenario.name, mode=mode, seed=seed, sim_s=watch.t, wall_s=wall,
        freq_error_pu=float(np.max(np.abs(f - sec.omega_ref))) if f.size else None,
        p_sharing_error_pu=err(mpp), q_sharing_error_pu=err(nqq), v_spread_pu=float(np.ptp(v)) if v.size else None,
        final={m.dg: dict(freq_pu=m.freq, p_pu=m.p, q_pu=m.q, v_pu=m.v) for m in meas},
        links=[dict(src=s.src, dst=s.dst, sent=s.sent, delivered=s.delivered, dropped=s.dropped) for s in watch.links],
        deadline_misses=watch.misses, late_max_s=watch.late_max, refused_setpoints=watch.rejected, files=files)


def run_in_process(scenario: str | None = None, seed: int = 0, out: Path | None = None,
                   duration: float | None = None) -> dict:
    """The in-process reference (bridge/reference.py) with the same summary as a launched run: the
    lockstep result without processes or middleware, for batch studies (no MCAP)."""
    from gridswarm.app.reference import run_reference

    sc = load_scenario(resolve_scenario(scenario or "default"))
    cfg = run_config(sc)
    duration = duration if duration is not None else sc.run.duration
    t0 = time.monotonic()
    ref = run_reference(cfg, duration, seed)
    watch = Watch(t=duration, links=ref.links, meas={m.dg: m for m in ref.meas[-1]})
    files = []
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        files = [str(out / "summary.json")]
    result = summary(cfg, watch, "reference", seed, time.monotonic() - t0, files)
    result["messages_sent"] = ref.sent
    result["settling"] = settling(cfg, ref)
    if out is not None:
        (out / "summary.json").write_text(json.dumps(result, indent=1))
    return result


def settling(cfg, ref) -> dict:
    """After the last scenario event: when the frequency error, the m_P P spread and the n_Q Q
    spread come back and stay within 1 % of their peaks [s after the event], and the peaks [pu]."""
    t = np.array([ms[0].t for ms in ref.meas])
    events = [e.t for e in cfg.scenario.events if e.t < t[-1]]
    t_ev = events[-1] if events else 0.0
    sel = t >= t_ev
    arr = lambda f: np.array([[f(m) for m in ms] for ms in ref.meas])[sel]  # noqa: E731
    series = dict(freq=np.max(np.abs(arr(lambda m: m.freq) - cfg.secondary.omega_ref), axis=1),
                  p_sharing=np.ptp(arr(lambda m: m.m_p * m.p), axis=1),
                  q_sharing=np.ptp(arr(lambda m: m.n_q * m.q), axis=1))
    out = {"after_event_s": t_ev}
    for name, e in series.items():
        peak = float(e.max())
        above = np.flatnonzero(e > 0.01 * peak)
        out[name] = dict(peak_pu=peak, settle_1pct_s=float(t[sel][above[-1]] - t_ev) if above.size else 0.0,
                         final_pu=float(e[-1]))
    return out


def launch(scenario: str | None = None, mode: str | None = None, scale: float | None = None, seed: int = 0,
           out: Path | None = None, duration: float | None = None, progress: bool = True) -> dict:
    path = resolve_scenario(scenario or "default")
    sc = load_scenario(path)
    cfg = run_config(sc)
    mode = mode or cfg.plant.mode
    scale = scale or cfg.plant.scale
    duration = duration if duration is not None else sc.run.duration
    run = f"{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    out = Path(out) if out else Path("runs") / run
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(run)
    state = current_run_file()
    state.parent.mkdir(parents=True, exist_ok=True)
    state.write_text(json.dumps(dict(run=run, endpoint=endpoint, agents=list(cfg.agents), out=str(out))))
    common = ["--run", run, "--endpoint", endpoint]
    procs: list[tuple[str, subprocess.Popen]] = []
    logs = out / "logs"
    logs.mkdir(exist_ok=True)

    def start(name: str, args: list[str]):
        with open(logs / f"{name}.log", "wb") as log:
            procs.append((name, subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)))

    watch = Watch()
    t0 = time.monotonic()
    interrupted, cpu = False, {}
    try:
        start("router", _cli("router", "--endpoint", endpoint))
        _wait_port(endpoint, procs)
        with open_session(endpoint) as z:
            def on_alive(s):
                with watch.lock:
                    name = "/".join(str(s.key_expr).split("/")[-2:])
                    (watch.alive.add if s.kind == zenoh.SampleKind.PUT else watch.alive.discard)(name)

            def tolerant(kind, handle):
                """Malformed traffic is for the processes to count; the launcher only skips it."""
                def cb(s):
                    try:
                        handle(M.decode(kind, s.payload.to_bytes()))
                    except M.BadMessage:
                        pass
                return cb

            def on_clock(c):
                watch.t, watch.rtf, watch.misses, watch.rejected = c.t, c.rtf, c.deadline_misses, c.rejected
                watch.late_max = c.late_max_s


            def on_stats(st):
                watch.links = st.links
                watch.n_msgs = sum(ln.delivered for ln in st.links)

            def on_event(e):
                if e.source == "plant" and e.text.startswith("plant done"):
                    watch.done.set()

            def on_meas(s):  # keep the newest raw payload per converter: decoded once, at the end
                watch.meas[str(s.key_expr).rsplit("/", 1)[-1]] = s.payload.to_bytes()

            subs = [z.liveliness().declare_subscriber(keys.all_alive, on_alive, history=True),
                    z.declare_subscriber(keys.clock, tolerant(M.Clock, on_clock)),
                    z.declare_subscriber(f"{keys.root}/plant/meas/*", on_meas),
                    z.declare_subscriber(keys.link_stats, tolerant(M.LinkStats, on_stats)),
                    z.declare_subscriber(keys.events, tolerant(M.Event, on_event))]
            start("recorder", _cli("record", *common, "--out", out / "run.mcap"))
            _wait_alive(watch, {"recorder/recorder"}, procs)
            start("bridge", _cli("bridge", path, *common, "--mode", mode, "--scale", scale, "--seed", seed))
            for dg in cfg.agents:
                start(dg, _cli("agent", path, "--dg", dg, *common, "--mode", mode))
            _wait_alive(watch, {"bridge/bridge"} | {f"agent/{dg}" for dg in cfg.agents}, procs)
            start("plant", _cli("plant", path, *common, "--mode", mode, "--scale", scale, "--duration", duration))
            cpu0, wall_run = _cpu_seconds(procs), time.monotonic()
            bar = _progress(duration) if progress else None
            last = (time.monotonic(), 0)
            while not watch.done.is_set():
                ended = {n: p.returncode for n, p in procs if p.poll() is not None and n in ("plant", "router")}
                if ended.get("plant") == 0:  # finished; its last messages may still be on their way
                    watch.done.wait(1.0)
                    break
                if ended:
                    name = next(iter(ended))
                    raise RuntimeError(f"{name} process ended early (code {ended[name]}); see {logs / (name + '.log')}")
                time.sleep(0.2)
                if bar is not None:
                    now = time.monotonic()
                    rate = (watch.n_msgs - last[1]) / max(now - last[0], 1e-9)
                    last = (now, watch.n_msgs)
                    bar.n = round(min(watch.t, duration), 2)
                    bar.set_postfix_str(f"RTF {watch.rtf:5.2f}  links {rate:6.0f} msg/s  misses {watch.misses}")
                    bar.refresh()
            if bar is not None:
                bar.n = duration
                bar.close()
            wall_run = time.monotonic() - wall_run
            cpu = {n: (c - cpu0.get(n, 0.0)) / wall_run for n, c in _cpu_seconds(procs).items()}
            time.sleep(1.2)  # the bridge publishes its final link counters
            z.put(keys.control, M.encode(M.Control(op="stop")))
            time.sleep(0.5)
            for s in subs:
                s.undeclare()
    except KeyboardInterrupt:
        interrupted = True
        try:
            with open_session(endpoint) as z:
                z.put(keys.control, M.encode(M.Control(op="stop")))
        except Exception:  # noqa: BLE001 - the router may already be gone
            pass
    finally:
        _stop_all(procs)
    files = [str(out / "run.mcap"), str(out / "summary.json")]
    wall = time.monotonic() - t0
    result = summary(cfg, watch, mode, seed, wall, files)
    result["interrupted"] = interrupted
    # CPU share of each process while the plant ran: CPU seconds / wall seconds (1.0 = one core).
    result["cpu_share"] = {name: round(share, 4) for name, share in cpu.items()}
    (out / "summary.json").write_text(json.dumps(result, indent=1))
    return result


def _cpu_seconds(procs) -> dict[str, float]:
    """User + system CPU seconds of each child (and its children) so far."""
    import psutil

    out = {}
    for name, p in procs:
        try:
            proc = psutil.Process(p.pid)
            out[name] = sum(sum(q.cpu_times()[:2]) for q in [proc] + proc.children(recursive=True))
        except psutil.NoSuchProcess:
            pass
    return out


def _progress(duration: float):
    from tqdm import tqdm

    return tqdm(total=duration, unit="sim s", bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s {postfix}",
                file=sys.stderr, disable=None)  # no bar when stderr is not a terminal


def _wait_port(endpoint: str, procs, timeout: float = 10.0):
    host, port = endpoint.split("/")[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex((host, int(port))) == 0:
                return
        time.sleep(0.05)
    raise RuntimeError(f"the Zenoh router did not come up on {endpoint}")


def _wait_alive(watch: Watch, names: set, procs, timeout: float = 60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with watch.lock:
            if names <= watch.alive:
                return
        dead = [n for n, p in procs if p.poll() is not None]
        if dead:
            raise RuntimeError(f"process {dead[0]} exited during start-up (code {dict(procs)[dead[0]].returncode})")
        time.sleep(0.05)
    raise RuntimeError(f"processes not alive after {timeout} s: {sorted(names - watch.alive)}")


def _stop_all(procs, grace: float = 5.0):
    """Every child ends: it stops on Control, else SIGTERM, else SIGKILL (its process group)."""
    deadline = time.monotonic() + grace
    for name, p in reversed(procs):  # plant and agents first, the recorder and the router last
        if name == "router" and p.poll() is None:
            p.send_signal(signal.SIGTERM)
        while p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(2.0)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
