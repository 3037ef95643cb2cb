"""``gridswarm run``: start the swarm, watch every process, stop it cleanly, summarise it.

Processes (each its own OS process, spawned with ``python -m gridswarm <role verb>``, never
forked, each in its own process group): router, recorder, bridge, one agent per converter, plant.
The launcher waits for their liveliness tokens, shows the run's progress (gridswarm/app/progress.py:
sim time, elapsed, ETA, real-time factor, link messages per simulated second), and watches every
child:

* the run is complete when the plant's last ``Clock`` says ``done`` and the plant has exited;
* an agent that dies is recorded (exit status, sim and wall time) and the run goes on without it;
  so does one that lockstep has dropped for not answering (the plant's or the bridge's
  "dropped" event): its process is stopped and its entry in the summary says ``dropped`` and why;
  so does the live view's viewer (``view``: gridswarm/app/live.py), started before the plant;
* the plant, the bridge, the recorder or the router dying ends the run at once with an error
  naming it (the run cannot go on without them);
* SIGTERM, SIGINT (Ctrl-C) and SIGHUP to the launcher stop every child, at any stage.

Every way out writes ``summary.json`` in the run folder (``interrupted``, ``ended_by``, each role's
exit status and death time, the health verdict on every measurement seen, ``status``) and stops
every child: ``Control("stop")`` on a normal end, SIGTERM otherwise, SIGKILL for a child that
does not exit in time. A run never overwrites an
earlier one: the default folder is new (``runs/<run>``), an existing non-empty ``--out`` is
refused unless ``force``. The folder also gets ``scenario.toml``, the scenario as run (``extends``
and ``--set`` resolved, CSV tables written in): every process loads that file, and the recorder
puts it into the MCAP. While it runs, a state file (``<XDG_STATE_HOME>/gridswarm/runs/<run>.json``:
run, endpoint, agents, folder, launcher pid; gridswarm/app/runstate.py) lets ``gridswarm links``
find it.
"""

from __future__ import annotations

import ast
import json
import math
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec
import zenoh

from gridswarm.app import deploy
from gridswarm.app.deploy import Deployment
from gridswarm.app.health import HealthWatch, run_status
from gridswarm.app.progress import Progress
from gridswarm.app.runstate import state_dir
from gridswarm.app.summary import Observed, change_periods, summary
from gridswarm.bridge import messages as M
from gridswarm.bridge.access import agent_principal
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.role import DROPPED, LAUNCHER_ENV
from gridswarm.bridge.session import CONFIG_ENV, open_session
from gridswarm.errors import InputError, RunError
from gridswarm.scenario import Scenario

STOPPED = "stopped: "  # the skeleton's last event of a role, with its counters (bridge/role.py)
ESSENTIAL = ("plant", "bridge", "recorder", "router")  # the run cannot go on without these
AGENT_HOST = "agents-"  # child name prefix of a process hosting several agents
VIEWER = "viewer"  # the live view's process: watched, never essential
POLL = 0.1  # [wall s] how often the launcher looks at its children
CPU_EVERY = 1.0  # [wall s] how often it reads their CPU times
BACKLOG = 1 << 16  # samples of a drained subscription between two looks (30 s of the default case's Meas in lockstep)
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
ROUTER_TRIES = 5  # free ports a run of its own tries for its router (another run may take the one it picked)
EXIT_GRACE = 3.0  # [wall s] more for a child that has said "stopped" to exit before SIGKILL


class Interrupted(Exception):
    """The launcher received a stop signal."""


def agent_processes(agents: list[str], per_process: int | None) -> dict[str, list[str]]:
    """Which agents each agent process hosts, by child name. ``per_process`` None: one each while
    the agents are few for the cores (at most 4 per core), else about two processes per core."""
    if per_process is None:
        cores = os.cpu_count() or 1
        per_process = 1 if len(agents) <= 4 * cores else -(-len(agents) // (2 * cores))
    if per_process < 1:
        raise InputError(f"--agents-per-process must be >= 1, got {per_process}")
    if per_process == 1:
        return {dg: [dg] for dg in agents}
    groups = [agents[i : i + per_process] for i in range(0, len(agents), per_process)]
    return {f"{AGENT_HOST}{g[0]}-{g[-1]}": g for g in groups}


def local_deployment(sc: Scenario, folder: Path, run: str) -> Deployment:
    """The Zenoh configuration of a run on this machine: a router on a free loopback port, one
    random password per process (in ``<run folder>/.zenoh``, readable by this user only) and the
    access control of a deployment, so no other local process can join or act for a role."""
    private = folder / ".zenoh"
    private.mkdir(mode=0o700, exist_ok=True)
    private.chmod(0o700)
    return deploy.write(sc, private, run, f"tcp/127.0.0.1:{free_port()}", "usrpwd")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_run_name(prefix: str) -> str:
    """``<prefix>-<date>-<time>-<pid>-<random tag>``: the pid and the tag tell apart runs started
    in the same second by one process (a sweep's) or by several."""
    return f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}-{secrets.token_hex(2)}"


def run_folder(out: Path | None, run: str, force: bool) -> Path:
    """The run's folder: new, or an existing one only when empty or with ``force``."""
    folder = Path(out) if out else Path("runs") / run
    if folder.exists() and not folder.is_dir():
        raise InputError(f"--out {folder}: exists and is not a folder")
    if folder.is_dir() and any(folder.iterdir()):
        if not force:
            raise InputError(f"--out {folder}: holds an earlier run; choose a new folder or pass --force to replace it")
        for name in ("run.mcap", "summary.json", "scenario.toml", "logs", ".zenoh"):
            p = folder / name
            shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        folder.chmod(0o700)  # the recording, the logs and the credentials: this user's only
        probe = folder / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"--out {folder}: cannot write there ({exc.strerror})") from None
    return folder


def exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


@dataclass
class Child:
    name: str  # "router", "recorder", "bridge", "plant" or the converter name of an agent
    proc: subprocess.Popen
    log: Path
    exit_code: int | None = None
    died_at_s: float | None = None  # sim time when it was seen gone (unplanned ends only)
    died_wall_s: float | None = None  # wall seconds after the launch
    dropped: str | None = None  # why lockstep dropped it (it did not answer), when it did

    @property
    def role(self) -> str:
        return self.name if self.name in ESSENTIAL or self.name == VIEWER else "agent"

    def report(self) -> dict:
        return dict(
            exit_code=self.exit_code, died_at_s=self.died_at_s, died_wall_s=self.died_wall_s, dropped=self.dropped
        )


class Launcher:
    """One launched run; ``run()`` returns its summary (also written to summary.json)."""

    def __init__(
        self,
        sc: Scenario,
        mode: str | None = None,
        scale: float | None = None,
        seed: int = 0,
        out: Path | None = None,
        duration: float | None = None,
        progress: bool = True,
        force: bool = False,
        deployment: Path | None = None,
        agents_per_process: int | None = None,
        view: str | None = None,
        web_port: int = 0,
        view_hold: bool = False,
    ):
        self.sc, self.swarm = sc, sc.needs_swarm()
        self.mode = mode or self.swarm.plant.mode
        self.scale = scale or self.swarm.plant.scale
        self.duration = duration if duration is not None else sc.run.duration
        if not self.duration > 0:
            raise InputError(f"--duration must be > 0 s, got {self.duration!r}")
        if not self.scale > 0:
            raise InputError(f"--scale must be > 0 (sim seconds per wall second), got {self.scale!r}")
        if view:
            from gridswarm.app.live import check_view

            check_view(view)  # before anything starts
        if not (isinstance(seed, int) and 0 <= seed < 2**63):
            raise InputError(f"--seed must be an integer in [0, 2**63), got {seed!r}")
        self.seed, self.progress = seed, progress
        self.hosts = agent_processes(list(self.swarm.agents), agents_per_process)  # checked before anything starts
        given = Deployment.load(deployment) if deployment is not None else None
        self.run_name = given.run if given else new_run_name(sc.name)
        self.own_deployment = given is None
        self.folder = run_folder(out, self.run_name, force)
        (self.folder / "logs").mkdir(exist_ok=True)
        self.scenario_file = self.folder / "scenario.toml"
        self.scenario_file.write_text(sc.to_toml())
        self.keys = Keys(self.run_name)
        self.dep = given or local_deployment(sc, self.folder, self.run_name)
        self.endpoint = self.dep.endpoint
        self.children: list[Child] = []
        self.health = HealthWatch.of(sc)  # every measurement goes by it
        self.seen = Observed(health=self.health)
        self.meas_raw: dict[str, bytes] = {}
        self.dispatch_raw: list[bytes] = []
        self.sync_raw: list[bytes] = []
        self.series_raw: list[bytes] = []
        self.blackstart_raw: list[bytes] = []
        self.dso_raw: list[bytes] = []
        self.out_raw: list[bytes] = []
        self.stopped: dict[str, str] = {}  # source: the text of its "stopped" event (its counters)
        self.dropped: dict[str, str] = {}  # agent (or "dso") lockstep dropped: the event's text
        self.left: dict[str, float] = {}  # "<role>/<ident>" -> when its liveliness ended [monotonic s]
        self.has_dso = sc.sync is not None or sc.blackstart is not None
        self.changes = set(change_periods(sc)) if sc.dispatch is not None else set()
        self.alive: set[str] = set()
        self.done = False  # the plant's Clock said done
        self.clocked = False  # a Clock has come: the plant's periods have begun
        self.link_counts: tuple[float, int] | None = None  # the newest LinkStats: (its sim time, delivered)
        self.link_rate: float | None = None  # [messages per sim s] between the last two LinkStats
        self.t0 = time.monotonic()
        self.state_file = state_dir() / f"{self.run_name}.json"
        self.z: zenoh.Session | None = None  # the launcher's session while the run goes on
        self.drained: list[tuple[zenoh.Subscriber, object]] = []  # FIFO subscriptions and their handlers
        self.view, self.web_port, self.view_hold = view, web_port, view_hold
        self.view_server = None  # the live view's Rerun viewer (live.ViewerServer), outside the children

    # -- children ------------------------------------------------------------------------------
    def start(self, name: str, *args) -> None:
        """Start child ``name`` (a role, a converter's agent, or a host of several agents) as
        ``gridswarm *args``, with its own Zenoh configuration: its credentials, and nothing else's
        (a host of agents gets the template ``clients/{principal}.json5``)."""
        log = self.folder / "logs" / f"{name}.log"
        cmd = [sys.executable, "-m", "gridswarm", *map(str, args)]
        if name == "router":
            cfg = self.dep.router_config
        elif name in self.swarm.agents:
            cfg = self.dep.client_config(agent_principal(name))
        elif name.startswith(AGENT_HOST):
            cfg = self.dep.client_config("launcher").with_name("{principal}.json5")
        else:
            cfg = self.dep.client_config(name)
        env = dict(os.environ, **{CONFIG_ENV: str(cfg), LAUNCHER_ENV: str(os.getpid())})
        with open(log, "wb") as f:
            proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True, env=env)
        self.children.append(Child(name, proc, log))

    def check_children(self) -> None:
        """Record every child that has ended; RunError when the run cannot go on, naming the child
        that went first: by when its liveliness ended (a role that dies takes its token with it,
        the roles that end because of it follow; the router first of all, as every token goes with
        it), then one killed by a signal, then the plant (when it ends, the others follow it out)."""
        self.stop_dropped()
        ended = [c for c in self.children if c.exit_code is None and c.proc.poll() is not None]
        for c in ended:
            c.exit_code = c.proc.returncode
        if any(c.name == "plant" and c.exit_code == 0 for c in ended):  # its last Clock may still be on its way
            deadline = time.monotonic() + 1.0
            while not self.done and time.monotonic() < deadline:
                time.sleep(0.01)
                self.drain()
        first = lambda c: (
            c.name != "router",
            self.left.get(alive_key(c.name), math.inf),
            c.exit_code >= 0,
            c.name != "plant",
        )
        for c in sorted(ended, key=lambda c: (*first(c), c.role not in ESSENTIAL)):
            if c.exit_code == 0 and self.done and c.name != "router":  # complete: the roles end with the plant
                continue
            c.died_at_s, c.died_wall_s = self.seen.t, round(time.monotonic() - self.t0, 3)
            self.event(f"the {c.name} process ended ({exit_text(c.exit_code)}) at t = {self.seen.t:.3f} s", "error")
            if c.role in ESSENTIAL:
                raise RunError(
                    f"the {c.name} process ended ({exit_text(c.exit_code)}) at t = {self.seen.t:.3f} s; see {c.log}"
                )
            who = {"dso": "the DSO", VIEWER: "the live viewer"}.get(c.name, f"agent {c.name}")
            print(
                f"gridswarm run: {who} ended "
                f"({exit_text(c.exit_code)}) at t = {self.seen.t:.3f} s; the run goes on without it",
                file=sys.stderr,
            )

    def stop_dropped(self) -> None:
        """Stop the process of every agent lockstep has dropped (a process hosting several goes on:
        its other agents still answer); its end is then recorded as any agent's."""
        for who, why in list(self.dropped.items()):
            child = next((c for c in self.children if c.name == who), None)
            if child is not None and child.dropped is None:
                child.dropped = why
                print(f"gridswarm run: lockstep {DROPPED}{who} at t = {self.seen.t:.3f} s: {why}", file=sys.stderr)
                _signal_group(child.proc, signal.SIGTERM)

    def event(self, text: str, level: str = "info") -> None:
        """An event of the launcher's (on its own key), recorded with the run's."""
        if self.z is not None:
            event = M.Event(self.seen.t, "launcher/launcher", text, level)
            self.z.put(self.keys.events("launcher", "launcher"), M.encode(event))

    def wait(self, ready, what: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not ready():
            self.drain()
            self.check_children()
            if time.monotonic() > deadline:
                raise RunError(f"{what} not up after {timeout:g} s; see {self.folder / 'logs'}")
            time.sleep(0.02)

    def start_router(self) -> None:
        """The run's router, up when it is itself listening (another run's router on the same port
        does not count). A run of its own picked a free loopback port a moment before; a run
        started at the same moment on this host may have picked the same one. A router that
        cannot listen there exits, and the run moves to another free port (a new local
        deployment), up to ROUTER_TRIES ports."""
        for _ in range(ROUTER_TRIES):
            self.start("router", "router", "--run", self.run_name, "--endpoint", self.dep.listen)
            router, port = self.children[-1], deploy._host_port(self.dep.listen)[2]
            deadline = time.monotonic() + 10.0
            while not listens(router.proc.pid, port):
                if router.proc.poll() is not None:
                    break
                if time.monotonic() > deadline:
                    raise RunError(f"the Zenoh router not up after 10 s; see {router.log}")
                time.sleep(0.02)
            else:
                return
            if not self.own_deployment or router.proc.returncode != 1:
                router.exit_code = router.proc.returncode
                raise RunError(f"the router process ended ({exit_text(router.proc.returncode)}); see {router.log}")
            self.children.remove(router)
            self.dep = local_deployment(self.sc, self.folder, self.run_name)
            self.endpoint = self.dep.endpoint
            self.write_state()
        raise RunError(f"the Zenoh router found no free port to listen on in {ROUTER_TRIES} tries; see {router.log}")

    # -- traffic (Zenoh callbacks and drained subscriptions: assignments only) -----------------
    def drain(self) -> None:
        for s, on_sample in self.drained:
            while (sample := s.try_recv()) is not None:
                on_sample(sample)

    def on_alive(self, s: zenoh.Sample) -> None:
        who = str(s.key_expr).split("/alive/", 1)[-1]
        (self.alive.add if s.kind == zenoh.SampleKind.PUT else self.alive.discard)(who)
        if s.kind != zenoh.SampleKind.PUT:
            self.left.setdefault(who, time.monotonic())

    def on_clock(self, s: zenoh.Sample) -> None:
        try:
            c = M.decode(M.Clock, s.payload.to_bytes())
        except M.BadMessage:
            return  # malformed traffic is for the processes to count
        self.seen.t, self.seen.rtf, self.seen.deadline_misses = c.t, c.rtf, c.deadline_misses
        self.seen.refused, self.seen.late_max_s = c.rejected, c.late_max_s
        self.done, self.clocked = self.done or c.done, True
        if c.pcc is not None:
            self.seen.pcc.append(c.pcc)
        if c.switches is not None and (not self.seen.switches or self.seen.switches[-1][1] != c.switches):
            self.seen.switches.append((c.t, c.switches))

    def on_stats(self, s: zenoh.Sample) -> None:
        try:
            st = M.decode(M.LinkStats, s.payload.to_bytes())
        except M.BadMessage:
            return
        self.seen.links = st.links
        delivered = sum(ln.delivered for ln in st.links)
        # The counters come about once a wall second, stamped with the bridge's sim time: the rate
        # is over the interval between two of them, not over the launcher's looks.
        if self.link_counts is not None and st.t > self.link_counts[0]:
            self.link_rate = (delivered - self.link_counts[1]) / (st.t - self.link_counts[0])
        self.link_counts = (st.t, delivered)

    def on_meas(self, s: zenoh.Sample) -> None:  # every one to the health watch, the newest raw one per converter
        raw = s.payload.to_bytes()
        self.meas_raw[str(s.key_expr).rsplit("/", 1)[-1]] = raw
        if self.has_dso:  # the synchronisation's transients and the black start's stages need the series
            self.series_raw.append(raw)
        try:
            m = M.decode(M.Meas, raw)
        except M.BadMessage:
            if (m := nonfinite_meas(raw)) is not None:
                self.health.see(m)
            return
        self.health.see(m)
        if m.seq in self.changes:  # a dispatch study is judged on the periods before its changes
            self.seen.before_change.setdefault(m.seq, {})[m.dg] = m

    def on_sync(self, s: zenoh.Sample) -> None:
        self.sync_raw.append(s.payload.to_bytes())

    def on_dso(self, s: zenoh.Sample) -> None:
        try:
            out = M.decode(M.AgentOut, s.payload.to_bytes())
        except M.BadMessage:
            return
        self.seen.refused_closes += sum(1 for m in out.msgs if isinstance(m, M.CloseReply) and not m.ok)

    def on_blackstart(self, s: zenoh.Sample) -> None:
        self.blackstart_raw.append(s.payload.to_bytes())

    def on_dso_status(self, s: zenoh.Sample) -> None:
        self.dso_raw.append(s.payload.to_bytes())

    def on_out(self, s: zenoh.Sample) -> None:
        self.out_raw.append(s.payload.to_bytes())

    def on_dispatch(self, s: zenoh.Sample) -> None:
        self.dispatch_raw.append(s.payload.to_bytes())

    def on_event(self, s: zenoh.Sample) -> None:
        try:
            e = M.decode(M.Event, s.payload.to_bytes())
        except M.BadMessage:
            return
        source = str(s.key_expr).split("/events/", 1)[-1]  # the key's: only that process may write it
        if e.text.startswith(STOPPED):
            self.stopped[source] = e.text[len(STOPPED) :]
        elif e.text.startswith(DROPPED) and source in ("plant/plant", "bridge/bridge"):
            who, _, why = e.text[len(DROPPED) :].partition(": ")
            self.dropped.setdefault(who, why)

    # -- the run -------------------------------------------------------------------------------
    def run(self) -> dict:
        ended_by, interrupted, cpu = "completed", False, {}
        handlers = self.trap_signals()
        try:
            self.write_state()
            cpu = self.launch()
        except Interrupted as exc:
            ended_by, interrupted = f"interrupted by {exc}", True
        except KeyboardInterrupt:
            ended_by, interrupted = "interrupted by SIGINT", True
        except RunError as exc:
            ended_by = f"error: {exc}"
        finally:
            for sig in STOP_SIGNALS:  # a second signal must not cut the clean-up short
                signal.signal(sig, signal.SIG_IGN)
            self.stop_all(clean=ended_by == "completed")
            if self.view_server is not None and (interrupted or not self.view_hold):
                self.view_server.stop()
            self.state_file.unlink(missing_ok=True)
            for sig, h in handlers.items():
                signal.signal(sig, h)
        return self.write_summary(ended_by, interrupted, cpu)

    def trap_signals(self) -> dict:
        def stop(signum, _frame):
            raise Interrupted(signal.Signals(signum).name)

        old = {}
        for sig in STOP_SIGNALS:
            old[sig] = signal.signal(sig, stop)
        return old

    def write_state(self) -> None:
        """The run's state file (this user's only): how `gridswarm links` reaches the run, as the
        run's operator."""
        self.state_file.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        deploy.write_private(
            self.state_file,
            json.dumps(
                dict(
                    run=self.run_name,
                    endpoint=self.endpoint,
                    zenoh_config=str(self.dep.client_config("operator").resolve()),
                    agents=list(self.swarm.agents),
                    out=str(self.folder),
                    pid=os.getpid(),
                    started=time.time(),
                )
            ),
        )

    def launch(self) -> dict:
        path = self.scenario_file
        self.start_router()
        common = ["--run", self.run_name, "--endpoint", self.endpoint]
        with open_session(self.endpoint, path=self.dep.client_config("launcher")) as z:
            self.z = z
            k = self.keys
            # Every period's traffic is taken in batches at each look (a callback per message costs
            # each process a thread wake-up); the Clock before the Meas, so that none of the
            # measurements a Clock follows is left behind when it ends the run.
            self.drained = [
                (z.declare_subscriber(k.clock, zenoh.handlers.FifoChannel(BACKLOG)), self.on_clock),
                (z.declare_subscriber(f"{k.root}/plant/meas/*", zenoh.handlers.FifoChannel(BACKLOG)), self.on_meas),
            ]
            subs = [
                z.liveliness().declare_subscriber(k.all_alive, self.on_alive, history=True),
                *(s for s, _ in self.drained),
                z.declare_subscriber(k.link_stats, self.on_stats),
                z.declare_subscriber(f"{k.root}/agent/*/dispatch", self.on_dispatch),
                z.declare_subscriber(f"{k.root}/agent/*/sync", self.on_sync),
                z.declare_subscriber(k.dso_out, self.on_dso),
                z.declare_subscriber(k.all_events, self.on_event),
            ]
            if self.sc.blackstart is not None:
                subs += [
                    z.declare_subscriber(f"{k.root}/agent/*/blackstart", self.on_blackstart),
                    z.declare_subscriber(k.dso_status, self.on_dso_status),
                    z.declare_subscriber(f"{k.root}/agent/*/out", self.on_out),
                ]
            try:
                self.start("recorder", "record", *common, "--out", self.folder / "run.mcap", "--scenario", path)
                self.wait(lambda: "recorder/recorder" in self.alive, "the recorder")
                if self.view:
                    self.start_view(common)
                self.start(
                    "bridge", "bridge", path, *common, "--mode", self.mode, "--scale", self.scale, "--seed", self.seed
                )
                for name, dgs in self.hosts.items():
                    self.start(name, "agent", path, "--dg", ",".join(dgs), *common, "--mode", self.mode)
                need = {"bridge/bridge"} | {f"agent/{dg}" for dg in self.swarm.agents}
                need |= {f"{VIEWER}/{VIEWER}"} if self.view else set()
                if self.has_dso:
                    self.start("dso", "dso", path, *common, "--mode", self.mode)
                    need.add("dso/dso")
                self.wait(lambda: need <= self.alive, "the bridge, the agents and the DSO")
                self.start(
                    "plant",
                    "plant",
                    path,
                    *common,
                    "--mode",
                    self.mode,
                    "--scale",
                    self.scale,
                    "--duration",
                    self.duration,
                )
                cpu = self.watch()
                z.put(k.control, M.encode(M.Control(op="stop")))
                self.wait_exit([c for c in self.children if c.name != "router"], 5.0)
            except BaseException:
                self.stop_all(clean=False)  # before the session closes: the children must not wait for it
                raise
            finally:
                for s in subs:
                    s.undeclare()
                self.z, self.drained = None, []
        return cpu

    # -- the live view -------------------------------------------------------------------------
    def start_view(self, common: list) -> None:
        """The live view: its Rerun viewer (printed URL), then the viewer process."""
        from gridswarm.app.live import ViewerServer

        self.view_server = ViewerServer(self.view, self.web_port, self.folder / "logs" / "viewer-server.log")
        print(f"gridswarm run: live view ({self.view}, 127.0.0.1 only): {self.view_server.url}", file=sys.stderr)
        self.wait(self.view_server.up, "the live view's Rerun viewer", 30.0)
        self.start(VIEWER, "view", self.scenario_file, *common, "--connect", self.view_server.grpc)

    def servers(self) -> list[Child]:
        """The live view's Rerun viewer as a Child, for its CPU share only."""
        s = self.view_server
        return [Child("viewer-server", s.proc, self.folder / "logs" / "viewer-server.log")] if s else []

    def hold_view(self) -> None:
        """After the run: keep the web viewer up until Ctrl-C (or until it is closed), then stop it."""
        s = self.view_server
        if s is None or s.kind != "web" or not s.alive():
            return
        sys.stdout.flush()
        print(f"gridswarm run: run finished; the viewer is still at {s.url}  - Ctrl-C to close", file=sys.stderr)
        try:
            s.hold()
        finally:
            s.stop()

    def watch(self) -> dict:
        """Until the plant is done and gone; returns the CPU share of each child and of the launcher
        over the plant's periods (from its first Clock; from its start when the run is too short
        for a sample after that)."""
        samples = [(time.monotonic(), self.cpu_seconds())]  # (wall, CPU seconds so far per process)
        first = None  # the sample taken at the first Clock
        plant = next(c for c in self.children if c.name == "plant")

        def sample() -> None:  # a process that has exited keeps its last CPU time
            samples.append((time.monotonic(), dict(samples[-1][1], **self.cpu_seconds())))

        with Progress(f"run {self.sc.name}", self.duration, "sim s", decimals=2, show=self.progress, delay_s=0) as bar:
            while not (self.done and plant.exit_code is not None):
                self.drain()
                if first is None and self.clocked:
                    sample()
                    first = len(samples) - 1
                self.check_children()
                time.sleep(POLL)
                if time.monotonic() - samples[-1][0] >= CPU_EVERY:  # the roles exit with the plant: sample now
                    sample()
                bar.set(self.seen.t, self.progress_note())
        (w0, c0), (w1, c1) = samples[first if first is not None and first < len(samples) - 1 else 0], samples[-1]
        return {n: round((c - c0.get(n, 0.0)) / max(w1 - w0, 1e-9), 4) for n, c in c1.items()}

    def progress_note(self) -> str:
        """The real-time factor, the links' delivery rate [messages per simulated second] over the
        last interval the bridge's counters cover, the deadline misses."""
        rate = "-" if self.link_rate is None else f"{self.link_rate:.0f}"
        return f"RTF {self.seen.rtf:.2f}, links {rate} msg/sim s, misses {self.seen.deadline_misses}"

    def cpu_seconds(self) -> dict[str, float]:
        t = os.times()
        return dict(cpu_seconds(self.children + self.servers()), launcher=t.user + t.system)

    def wait_exit(self, children: list[Child], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while any(c.proc.poll() is None for c in children) and time.monotonic() < deadline:
            time.sleep(0.02)

    def stop_all(self, clean: bool) -> None:
        """Every child ends. After a clean end they are stopping already (Control "stop"); else
        SIGTERM at once. Whatever is still running after the grace gets SIGKILL, except that a role
        that has said "stopped" (it is only exiting, slowly on a loaded machine) gets
        ``EXIT_GRACE`` more first. The router last."""
        rest = [c for c in self.children if c.name != "router"]
        router = [c for c in self.children if c.name == "router"]
        for group in (rest, router):
            if not clean or group is router:
                for c in group:
                    if c.proc.poll() is None:
                        _signal_group(c.proc, signal.SIGTERM)
            self.wait_exit(group, 2.0)
            self.wait_exit([c for c in group if alive_key(c.name) in self.stopped], EXIT_GRACE)
            for c in group:
                if c.proc.poll() is None:
                    _signal_group(c.proc, signal.SIGKILL)
                    c.proc.wait()
        for c in self.children:
            if c.exit_code is None:
                c.exit_code = c.proc.returncode

    def write_summary(self, ended_by: str, interrupted: bool, cpu: dict) -> dict:
        for dg, raw in self.meas_raw.items():
            try:
                self.seen.meas[dg] = M.decode(M.Meas, raw)
            except M.BadMessage:
                pass
        for kind, raws, into in (
            (M.DispatchStatus, self.dispatch_raw, self.seen.dispatch),
            (M.SyncStatus, self.sync_raw, self.seen.sync),
            (M.BlackStartStatus, self.blackstart_raw, self.seen.blackstart),
            (M.DsoStatus, self.dso_raw, self.seen.dso),
            (M.AgentOut, self.out_raw, self.seen.outs),
        ):
            for raw in raws:
                try:
                    into.append(M.decode(kind, raw))
                except M.BadMessage:
                    pass
        for raw in self.series_raw:
            try:
                m = M.decode(M.Meas, raw)
            except M.BadMessage:
                continue
            self.seen.series.setdefault(m.dg, []).append((m.t, m.p_f, m.q_f, m.freq))
            if self.sc.blackstart is not None:
                self.seen.trace.setdefault(m.dg, []).append(m)
        for source, text in self.stopped.items():
            try:
                self.seen.counters[source] = ast.literal_eval(text)
            except (ValueError, SyntaxError):
                pass  # not a role's counters (the skeleton writes them as a Python literal)
        self.seen.scale = self.scale
        mcap = self.folder / "run.mcap"  # not there when the run was stopped before the recorder began
        files = [str(mcap)] * mcap.exists() + [str(self.folder / f) for f in ("summary.json", "scenario.toml")]
        self.seen.lost = [c.name for c in self.children if c.role == "agent" and c.died_at_s is not None]
        self.seen.lost += [dg for dg in self.dropped if dg in self.swarm.agents and dg not in self.seen.lost]
        result = summary(self.sc, self.seen, self.mode, self.seed, time.monotonic() - self.t0, files)
        result.update(
            run=self.run_name,
            completed=ended_by == "completed",
            interrupted=interrupted,
            ended_by=ended_by,
            roles={c.name: c.report() for c in self.children},
            cpu_share=cpu,  # CPU seconds / wall seconds while the plant ran (1.0 = one core)
            status=run_status(ended_by == "completed", interrupted, result["health"]["verdict"]),
        )
        (self.folder / "summary.json").write_text(json.dumps(result, indent=1))
        return result


def nonfinite_meas(raw: bytes) -> M.Meas | None:
    """The measurement of a payload that fails to decode only because the plant measured a
    non-finite value (JSON has no NaN: it travels as null), with NaN in its place; None for any
    other malformed payload."""
    try:
        d = msgspec.json.decode(raw)
        if not isinstance(d, dict) or None not in d.values():
            return None
        return msgspec.convert({k: math.nan if v is None else v for k, v in d.items()}, M.Meas)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None


def alive_key(name: str) -> str:
    """The liveliness name ("<role>/<ident>") of child ``name``."""
    if name in ESSENTIAL or name in (VIEWER, "dso"):
        return f"{name}/{name}"
    return f"agent/{name}"


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
        if sig == signal.SIGTERM:  # a stopped (frozen) process must run to see it
            os.killpg(proc.pid, signal.SIGCONT)
    except ProcessLookupError:
        pass


def listens(pid: int, port: int) -> bool:
    """Whether process ``pid`` has a TCP socket listening on ``port``."""
    import psutil

    try:
        conns = psutil.Process(pid).net_connections("tcp")
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return False
    return any(c.status == psutil.CONN_LISTEN and c.laddr.port == port for c in conns)


def cpu_seconds(children: list[Child]) -> dict[str, float]:
    """User + system CPU seconds of each child (and its children) so far."""
    import psutil

    out = {}
    for c in children:
        try:
            proc = psutil.Process(c.proc.pid)
            out[c.name] = sum(sum(q.cpu_times()[:2]) for q in [proc] + proc.children(recursive=True))
        except psutil.NoSuchProcess:
            pass
    return out
