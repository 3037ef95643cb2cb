"""The image and the compose file, tested without a Docker engine (the machine the project is
developed on has none): the Dockerfile's warm-up, run here with the Dockerfile's environment, fills
the numba cache; the image runs a non-editable install as a user, not root; the build context is
only what the build copies. The compose file starts the router, then the recorder, then the roles,
each after the healthchecks it depends on pass; publishes the router on loopback; has an operator
service; and its recorder makes a new folder at each start. Its services, run as processes here
with their mounts mapped onto this host, make a run after which every service but the router
ends by itself, the recording complete, twice."""

import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader

from gridswarm.app import deploy
from gridswarm.app.cli import parser
from gridswarm.app.launcher import free_port
from gridswarm.bridge.keys import Keys
from gridswarm.bridge.recorder import read_messages
from gridswarm.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
ROLES_AFTER = {"router": {"condition": "service_healthy"}, "recorder": {"condition": "service_healthy"}}


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile: continuation lines joined, comments left out."""
    out, cur = [], ""
    for line in path.read_text().splitlines():
        if line.lstrip().startswith("#") or not (cur or line.strip()):
            continue
        cur += line.rstrip()
        if cur.endswith("\\"):
            cur = cur[:-1]
            continue
        op, _, args = cur.strip().partition(" ")
        out.append((op.upper(), args.strip()))
        cur = ""
    return out


DOCKERFILE = instructions(ROOT / "Dockerfile")
WARM_UP = next(i for i, (op, args) in enumerate(DOCKERFILE) if op == "RUN" and "gridswarm simulate" in args)


def shim(folder: Path) -> dict:
    """An environment whose ``gridswarm`` on PATH is this checkout's, run by this interpreter."""
    folder.mkdir(exist_ok=True)
    exe = folder / "gridswarm"
    exe.write_text(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} -m gridswarm "$@"\n')
    exe.chmod(0o755)
    return dict(os.environ, PATH=f"{folder}{os.pathsep}{os.environ['PATH']}", PYTHONPATH=str(ROOT))


def test_the_image_runs_a_wheel_as_a_user_with_its_cache_set_once():
    ops = [op for op, _ in DOCKERFILE]
    sets_cache = [i for i, (op, args) in enumerate(DOCKERFILE) if "NUMBA_CACHE_DIR=" in args]
    assert len(sets_cache) == 1 and DOCKERFILE[sets_cache[0]][0] == "ENV" and sets_cache[0] < WARM_UP
    users = [(i, args) for i, (op, args) in enumerate(DOCKERFILE) if op == "USER"]
    assert users and users[0][0] < WARM_UP and all(u not in ("root", "0") for _, u in users)
    (install,) = [args for op, args in DOCKERFILE if op == "RUN" and "pip install" in args]
    assert not re.search(r"(^|\s)(-e|--editable)(\s|$)", install) and "rm -rf /src" in install
    assert ops[-1] == "ENTRYPOINT" and DOCKERFILE[-1][1] == '["gridswarm"]'


def test_the_build_context_is_only_what_the_build_copies():
    lines = [ln for ln in (ROOT / ".dockerignore").read_text().splitlines() if ln and not ln.startswith("#")]
    assert lines[0] == "*"  # everything out, then back in only what the Dockerfile copies
    back = {ln[1:] for ln in lines if ln.startswith("!")}
    copied = {src for op, args in DOCKERFILE if op == "COPY" for src in args.split()[:-1]}
    assert back == copied
    assert not back & {"certs", "ca", "runs", "deploy", ".git", ".numba_cache"}


@pytest.mark.slow
@pytest.mark.extended
def test_the_warm_up_compiles_every_numba_kernel_into_the_cache(tmp_path):
    """The warm-up's RUN, in a shell with the Dockerfile's ENV (the cache folder moved here)."""
    env = shim(tmp_path / "bin")
    for op, args in DOCKERFILE[:WARM_UP]:
        if op == "ENV":
            env.update(kv.split("=", 1) for kv in shlex.split(args))
    cache = tmp_path / "numba"
    env["NUMBA_CACHE_DIR"] = str(cache)
    subprocess.run(["sh", "-c", DOCKERFILE[WARM_UP][1]], env=env, cwd=tmp_path, check=True, capture_output=True)
    files = [p.name for p in cache.rglob("*") if p.is_file()]
    assert {f.split("-")[0] for f in files if f.endswith(".nbi")} == {
        "emt._run",
        "emt._lu_solve",
        "reduced._deriv",
        "reduced._rk4",
    }
    assert len([f for f in files if f.endswith(".nbc")]) >= 4


@pytest.fixture(scope="module")
def services() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]


def test_compose_starts_router_recorder_roles_in_that_order(services):
    assert services["router"]["healthcheck"]["test"][0] == "CMD" and "depends_on" not in services["router"]
    assert services["recorder"]["healthcheck"]["test"] == ["CMD", "test", "-f", "/tmp/run/run.mcap"]
    assert services["recorder"]["depends_on"] == {"router": {"condition": "service_healthy"}}
    roles = set(services) - {"router", "recorder", "operator"}
    assert {"plant", "bridge", "agent-dg1"} <= roles
    for name in roles:
        assert services[name]["depends_on"] == ROLES_AFTER, name
    # the recording is the service's command; only the folder comes from the entrypoint
    recorder = parser().parse_args(services["recorder"]["command"])
    assert recorder.out == Path("/tmp/run/run.mcap") and recorder.until_end


def test_compose_up_waits_for_every_service_but_the_router(services):
    assert [n for n, s in services.items() if s.get("attach", True) is False] == ["router"]


def test_compose_publishes_the_router_on_loopback_only(services):
    (port,) = services["router"]["ports"]
    assert port == "${GS_PUBLISH:-127.0.0.1}:7447:7447"
    assert re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", port) == "127.0.0.1:7447:7447"  # compose's default when unset
    assert [n for n, s in services.items() if "ports" in s] == ["router"]


def test_compose_has_an_operator_for_links(services):
    op = services["operator"]
    assert op["profiles"] == ["operator"]  # `up` leaves it out; `docker compose run operator ...` runs it
    args = parser().parse_args(op["command"])
    assert (args.verb, args.run, args.endpoint) == ("links", "demo", "tls/router:7447")
    assert op["environment"]["GS_ZENOH_CONFIG"] == "/deploy/clients/operator.json5"


def test_the_router_healthcheck_passes_once_the_port_listens(services):
    port = free_port()
    test = [sys.executable, *(a.replace("7447", str(port)) for a in services["router"]["healthcheck"]["test"][2:])]
    assert subprocess.run(test, capture_output=True).returncode != 0
    with socket.create_server(("127.0.0.1", port)):
        assert subprocess.run(test, capture_output=True).returncode == 0


@pytest.mark.slow
def test_each_start_of_the_recorder_makes_a_new_folder(services, tmp_path):
    """The recorder's entrypoint, run twice by sh with a stand-in gridswarm that only creates its
    --out file: two folders runs/demo-<UTC time>/, the healthcheck's link at the newest."""
    stub = tmp_path / "bin" / "gridswarm"
    stub.parent.mkdir()
    stub.write_text('#!/bin/sh\nwhile [ "$1" != --out ]; do shift; done\n: > "$2"\n')
    stub.chmod(0o755)
    (tmp_path / "runs").mkdir()
    rec = Container("recorder", services["recorder"], tmp_path, dict(os.environ, PATH=f"{stub.parent}:/usr/bin:/bin"))
    for _ in range(2):
        rec.start(tmp_path / "recorder.log")
        assert rec.proc is not None and rec.proc.wait(10) == 0, (tmp_path / "recorder.log").read_text()
        time.sleep(1.0)  # the folders are named to the second; the first probe comes after 1 s
    folders = sorted((tmp_path / "runs").iterdir())
    assert [re.fullmatch(r"demo-\d{8}-\d{6}", f.name) is not None for f in folders] == [True, True]
    assert all((f / "run.mcap").is_file() for f in folders)
    assert (rec.private / "run").resolve() == folders[1] and rec.healthy()


class Container:
    """A compose service run as a process on this host: its command, environment and healthcheck
    with the container paths replaced by the host paths mounted there (``/tmp`` its own folder)."""

    def __init__(self, name: str, svc: dict, project: Path, env: dict):
        self.name, self.svc = name, svc
        self.private = project / ".containers" / name
        self.private.mkdir(parents=True, exist_ok=True)
        mounts = {"/tmp": str(self.private)}
        for v in svc.get("volumes", []):
            host, container = v.split(":")[:2]
            mounts[container] = str((project / host).resolve())
        pattern = re.compile("|".join(re.escape(c) for c in sorted(mounts, key=len, reverse=True)))
        self.host = lambda text: pattern.sub(lambda m: mounts[m.group()], text.replace("$$", "$"))
        self.env = dict(env, **{k: self.host(v) for k, v in svc.get("environment", {}).items()})
        self.proc: subprocess.Popen | None = None

    def start(self, log: Path) -> None:
        argv = [self.host(a) for a in (*self.svc.get("entrypoint", ["gridswarm"]), *self.svc["command"])]
        with open(log, "ab") as f:
            self.proc = subprocess.Popen(argv, env=self.env, stdout=f, stderr=subprocess.STDOUT)
        self.started = time.monotonic()

    def healthy(self) -> bool:
        """Docker's first probe comes one interval after the start (until then a link an earlier
        start left in the recorder's /tmp would pass for this one's)."""
        check = self.svc["healthcheck"]
        if time.monotonic() - self.started < float(check["interval"].removesuffix("s")):
            return False
        test = [self.host(a) for a in check["test"][1:]]
        test = [sys.executable if a == "python" else a for a in test]
        return subprocess.run(test, env=self.env, capture_output=True).returncode == 0


def compose_up(services: dict, project: Path, env: dict, kept: dict, operator_while_running: bool) -> dict:
    """What a plain `docker compose up` does, with processes: each service started once the
    healthchecks of what it depends on pass (one still running from an earlier `up`, in ``kept``,
    is not started again); it returns when every attached service has exited, and waits for no
    other (``attach: false``): those stay running, in ``kept``. No service is stopped: each must
    exit by itself after the run. The exit status of every attached service."""
    run = {n: kept.get(n) or Container(n, s, project, env) for n, s in services.items() if "profiles" not in s}
    attached = {n for n in run if services[n].get("attach", True)}
    kept.update((n, run[n]) for n in set(run) - attached)
    up = {n for n in run if run[n].proc is not None}
    links = None
    try:
        while len(up) < len(run):
            for n, c in run.items():
                deps = c.svc.get("depends_on", {})
                if n not in up and all(d in up and run[d].healthy() for d in deps):
                    c.start(project / f"{n}.log")
                    up.add(n)
            for n in up - {"plant"}:
                assert run[n].proc.poll() is None, f"{n} ended early: {(project / f'{n}.log').read_text()}"
            time.sleep(0.2)
        if operator_while_running:
            op = Container("operator", services["operator"], project, env)
            end = time.monotonic() + 30
            while links is None or (links.returncode and time.monotonic() < end):
                cmd = [op.host(a) for a in ("gridswarm", *op.svc["command"])]
                links = subprocess.run(cmd, env=op.env, capture_output=True, text=True, timeout=60)
        exits = {n: run[n].proc.wait(timeout=240) for n in attached}
    finally:
        for n in attached:  # only when a service did not end by itself: the test fails
            if run[n].proc and run[n].proc.poll() is None:
                run[n].proc.send_signal(signal.SIGTERM)
                run[n].proc.wait(timeout=30)
    if operator_while_running:
        assert links is not None and links.returncode == 0 and "DG1" in links.stdout, links
    return exits


def assert_complete(mcap: Path, roles: set[str]) -> None:
    """A recording its recorder finished (summary and footer) after the run's end: the plant's
    done Clock once, and the "stopped" event of every role that ended with it."""
    with open(mcap, "rb") as f:
        assert make_reader(f).get_summary() is not None, mcap
    events = Keys("demo").root + "/events/"
    msgs = [(topic, m) for topic, _, _, m in read_messages(mcap)]
    assert len([m for topic, m in msgs if topic == Keys("demo").clock and m.get("done")]) == 1, mcap
    stopped = {topic.removeprefix(events) for topic, m in msgs if m.get("text", "").startswith("stopped: ")}
    assert roles <= stopped, (mcap, roles - stopped)
    assert any(m.get("text") == "the run has ended: the recording is complete" for _, m in msgs), mcap


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_compose_services_end_by_themselves_and_keep_earlier_recordings(tmp_path):
    """The compose file `gridswarm deploy` writes for loopback (the endpoint and the certificates'
    folder the only differences from the shipped one), its services run as processes: after the
    plant's run every service but the router exits by itself with status 0, the recorder after the
    others (their last events are in its file), its file complete, so a plain `up` returns; the
    operator reached the bridge. A second `up`, on the router the first left running, records into
    a second folder and leaves the first alone."""
    sc = load_scenario("ch4_two_dg")  # 2 s, two agents: the smallest swarm
    ep = f"tls/127.0.0.1:{free_port()}"
    deploy.write(sc, tmp_path, "demo", ep, "tls", cert_root=str(tmp_path / "certs"), certs=True, compose=True)
    services = yaml.safe_load((tmp_path / "docker-compose.yml").read_text())["services"]
    env = shim(tmp_path / "bin")
    kept: dict[str, Container] = {}
    try:
        first = compose_up(services, tmp_path, env, kept, operator_while_running=True)
        assert set(first) == set(services) - {"router", "operator"} and set(kept) == {"router"}
        assert first == dict.fromkeys(first, 0), first
        router = kept["router"].proc
        assert router is not None and router.poll() is None  # the one service `up` does not wait for
        time.sleep(1.0)  # the folders are named to the second
        second = compose_up(services, tmp_path, env, kept, operator_while_running=False)
        assert second == dict.fromkeys(first, 0) and kept["router"].proc is router, second
    finally:
        for c in kept.values():  # `docker compose down`
            if c.proc is not None and c.proc.poll() is None:
                c.proc.send_signal(signal.SIGTERM)
                c.proc.wait(timeout=30)
    folders = sorted((tmp_path / "runs").iterdir())
    assert [re.fullmatch(r"demo-\d{8}-\d{6}", f.name) is not None for f in folders] == [True, True]
    roles = {"plant/plant", "bridge/bridge", *(f"agent/{dg}" for dg in sc.needs_swarm().agents)}
    for f in folders:
        assert_complete(f / "run.mcap", roles)
