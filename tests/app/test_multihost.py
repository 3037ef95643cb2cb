"""The swarm on three "hosts" for real: three Linux network namespaces on this machine, joined by
veth links on one bridge (a LAN), one Zenoh router per namespace with the access control of
``deploy.write_hosts``, the spokes' routers connected to the hub's. The plant, the bridge and the
recorder run on host a, agents DG1-DG4 on b, DG5-DG7 on c, each started as its compose service
would be (``ip netns exec NS python -m gridswarm <verb> ...`` with its own GS_ZENOH_CONFIG); no
launcher. Lockstep must equal the in-process reference bit for bit, across the hosts, with the
routers' links over plain TCP and over TLS (``write_hosts(tls=True)``)."""

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid

import pytest
from swarm_helpers import assert_equal_to_reference, messages

from gridswarm.app import deploy
from gridswarm.app.reference import run_reference
from gridswarm.scenario import SCENARIO_DIR, load_scenario

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

DURATION = 0.5
SUBNET = "10.231.0"


def _netns_unavailable() -> str | None:
    if os.geteuid() != 0:
        return "needs root (ip netns add)"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    probe = f"gsprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode:
        return f"ip netns add fails here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def sh(*args: str) -> None:
    subprocess.run(list(args), check=True, capture_output=True, text=True)


class Lan:
    """Namespaces ``<tag>a``, ``<tag>b``, ...: the first holds a bridge (the LAN's switch) with
    address .1; every other one a veth pair into that bridge, address .2, .3, ..."""

    def __init__(self, hosts: list[str]):
        self.tag = f"gs{uuid.uuid4().hex[:6]}"
        self.ns = {h: f"{self.tag}{h}" for h in hosts}
        self.addr = {h: f"{SUBNET}.{i + 1}" for i, h in enumerate(hosts)}

    def __enter__(self):
        try:
            for ns in self.ns.values():
                sh("ip", "netns", "add", ns)
                sh("ip", "-n", ns, "link", "set", "lo", "up")
            hub, *spokes = self.ns
            a = self.ns[hub]
            sh("ip", "-n", a, "link", "add", "br0", "type", "bridge")
            sh("ip", "-n", a, "addr", "add", f"{self.addr[hub]}/24", "dev", "br0")
            sh("ip", "-n", a, "link", "set", "br0", "up")
            for h in spokes:
                near, far = f"{self.tag}{h}0", f"{self.tag}{h}1"  # at most 15 characters
                sh("ip", "link", "add", near, "type", "veth", "peer", "name", far)
                sh("ip", "link", "set", near, "netns", a)
                sh("ip", "link", "set", far, "netns", self.ns[h])
                sh("ip", "-n", a, "link", "set", near, "master", "br0")
                sh("ip", "-n", a, "link", "set", near, "up")
                sh("ip", "-n", self.ns[h], "addr", "add", f"{self.addr[h]}/24", "dev", far)
                sh("ip", "-n", self.ns[h], "link", "set", far, "up")
            probe = "import socket, sys; s = socket.socket(); s.settimeout(3); sys.exit(s.connect_ex((sys.argv[1], 9)))"
            for h in spokes:  # the LAN works before anything runs on it: a refused connection (RST) is an answer
                r = subprocess.run(["ip", "netns", "exec", self.ns[h], sys.executable, "-c", probe, self.addr[hub]])
                assert r.returncode in (0, 111), f"host {h} cannot reach {self.addr[hub]} ({os.strerror(r.returncode)})"
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc):
        for ns in self.ns.values():  # deleting a namespace deletes its veth ends
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

    def start(self, host: str, config, args: list[str], log) -> subprocess.Popen:
        env = dict(os.environ, GS_ZENOH_CONFIG=str(config))
        cmd = ["ip", "netns", "exec", self.ns[host], sys.executable, "-m", "gridswarm", *args]
        return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)


def _wait_listening(lan: Lan, host: str, port: int, router: subprocess.Popen, log, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert router.poll() is None, f"the router of host {host} exited:\n{log.read_text()[-2000:]}"
        r = subprocess.run(["ip", "netns", "exec", lan.ns[host], "ss", "-ltn"], capture_output=True, text=True)
        if f":{port} " in r.stdout:
            return
        time.sleep(0.1)
    raise AssertionError(f"the router of host {host} does not listen on {port}")


@pytest.fixture
def lan():
    why = _netns_unavailable()
    if why:
        pytest.skip(f"several hosts as network namespaces: {why}")
    with Lan(["a", "b", "c"]) as net:
        yield net


@pytest.mark.parametrize("tls", [pytest.param(False, marks=pytest.mark.extended), True], ids=["tcp", "tls"])
def test_lockstep_across_three_hosts_equals_the_reference(lan, tmp_path, tls):
    sc_path = tmp_path / "s.toml"
    sc_path.write_text(f'extends = "{SCENARIO_DIR / "default.toml"}"\n[run]\nduration = {DURATION}\n')
    sc = load_scenario(sc_path)
    run, port = f"mh{uuid.uuid4().hex[:6]}", 7447
    hosts = [
        deploy.Host("a", lan.addr["a"], ("plant", "bridge", "recorder")),
        deploy.Host("b", lan.addr["b"], tuple(f"agent-DG{i}" for i in range(1, 5))),
        deploy.Host("c", lan.addr["c"], tuple(f"agent-DG{i}" for i in range(5, 8))),
    ]
    dep = deploy.write_hosts(sc, tmp_path, run, hosts, port, tls=tls)
    scen = str(sc_path)
    common = lambda p: ["--run", run, "--endpoint", dep.endpoint(p)]
    procs: dict[str, subprocess.Popen] = {}
    log = open(tmp_path / "roles.log", "w")
    tic = time.monotonic()
    try:
        for h in hosts:  # the hub first: the spokes connect to it
            args = ["router", "--run", run, "--endpoint", dep.router_listen(h.name)]
            procs[f"router-{h.name}"] = lan.start(h.name, dep.router_config(h.name), args, log)
            _wait_listening(lan, h.name, port, procs[f"router-{h.name}"], tmp_path / "roles.log")
        args = ["record", *common("recorder"), "--out", str(tmp_path / "run.mcap")]
        procs["recorder"] = lan.start("a", dep.client_config("recorder"), args, log)
        args = ["bridge", scen, *common("bridge"), "--mode", "lockstep", "--seed", "0"]
        procs["bridge"] = lan.start("a", dep.client_config("bridge"), args, log)
        for i in range(1, 8):
            p = f"agent-DG{i}"
            procs[p] = lan.start(
                dep.host_of(p).name,
                dep.client_config(p),
                ["agent", scen, "--dg", f"DG{i}", *common(p), "--mode", "lockstep"],
                log,
            )
        args = ["plant", scen, *common("plant"), "--mode", "lockstep", "--duration", str(DURATION)]
        procs["plant"] = lan.start("a", dep.client_config("plant"), args, log)
        assert procs["plant"].wait(timeout=240) == 0, (tmp_path / "roles.log").read_text()[-4000:]
        wall = time.monotonic() - tic
        time.sleep(0.5)  # the last messages reach the recorder
        for name in ["recorder", "bridge", *(f"agent-DG{i}" for i in range(1, 8))]:
            procs[name].send_signal(signal.SIGTERM)
        for name in ["recorder", "bridge", *(f"agent-DG{i}" for i in range(1, 8))]:
            assert procs[name].wait(timeout=30) == 0, name
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        log.close()
    ref = run_reference(sc, DURATION, seed=0)
    n = assert_equal_to_reference(messages(tmp_path / "run.mcap"), ref)
    assert n == 7 * int(round(DURATION / 0.01))
    link = "tls" if tls else "tcp"
    print(f"three hosts ({link}), lockstep {DURATION} s: {n} measurements equal to the reference; wall {wall:.1f} s")
