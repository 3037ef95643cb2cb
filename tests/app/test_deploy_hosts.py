"""deploy.write_hosts: one router per host, the spokes connected to the hub, each router holding the
credentials and grants of its own host's principals only, the neighbour router allowed the run's
keys (the swarm on them runs in test_multihost.py)."""

import json
import stat

import pytest
import zenoh

from gridswarm.app import deploy
from gridswarm.errors import InputError
from gridswarm.scenario import load_scenario

HOSTS = [
    deploy.Host("a", "10.0.0.1", ("plant", "bridge", "recorder", "operator")),
    deploy.Host("b", "10.0.0.2", tuple(f"agent-DG{i}" for i in range(1, 5))),
    deploy.Host("c", "10.0.0.3", tuple(f"agent-DG{i}" for i in range(5, 8))),
]


def _json5(path):
    return json.loads("".join(ln for ln in path.read_text().splitlines(keepends=True) if not ln.startswith("//")))


def test_routers_clients_and_grants(tmp_path):
    dep = deploy.write_hosts(load_scenario("default"), tmp_path, "R", HOSTS, 7450)
    hub, b = _json5(dep.router_config("a")), _json5(dep.router_config("b"))
    assert hub["connect"]["endpoints"] == [] and hub["listen"]["endpoints"] == ["tcp/0.0.0.0:7450"]
    assert b["connect"]["endpoints"] == ["tcp/10.0.0.1:7450"] and b["listen"]["endpoints"] == ["tcp/127.0.0.1:7450"]
    # the hub knows the spokes' routers by user name, a spoke knows the hub by its fixed Zenoh id
    subjects = {s["id"]: s for s in hub["access_control"]["subjects"]}
    assert set(subjects) == {"plant", "bridge", "recorder", "operator", "router-b", "router-c"}
    assert subjects["router-b"] == {"id": "router-b", "usernames": ["router-b"]}
    sb = {s["id"]: s for s in b["access_control"]["subjects"]}
    assert set(sb) == {"agent-DG1", "agent-DG2", "agent-DG3", "agent-DG4", "router-a"}
    assert sb["router-a"]["zids"] == [hub["id"]]
    assert b["transport"]["auth"]["usrpwd"]["user"] == "router-b"
    users = (dep.folder / "a" / "users.txt").read_text()
    assert f"router-b:{b['transport']['auth']['usrpwd']['password']}\n" in users
    assert "agent-DG1" not in users and "plant" not in (dep.folder / "b" / "users.txt").read_text()
    assert hub["access_control"]["default_permission"] == "deny"
    # every process connects to its own host's router, with its own credentials
    c = _json5(dep.client_config("agent-DG6"))
    assert dep.client_config("agent-DG6").parent.parent.name == "c"
    assert c["connect"]["endpoints"] == ["tcp/127.0.0.1:7450"]
    assert c["transport"]["auth"]["usrpwd"]["user"] == "agent-DG6"
    assert c["timestamping"]["enabled"]["client"] is True  # link delays are timed from the put
    for f in dep.folder.rglob("*"):
        if f.is_file() and f.name != "hosts.json":
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    m = json.loads((dep.folder / "hosts.json").read_text())
    assert m["hub"] == "a" and [h["name"] for h in m["hosts"]] == ["a", "b", "c"]


def test_every_principal_on_one_host(tmp_path):
    sc = load_scenario("default")
    with pytest.raises(InputError, match="twice"):
        deploy.write_hosts(sc, tmp_path, "R", [*HOSTS, deploy.Host("d", "10.0.0.4", ("plant",))])
    with pytest.raises(InputError, match="unknown"):
        deploy.write_hosts(sc, tmp_path, "R", [deploy.Host("a", "10.0.0.1", ("agent-DG9",))])


def test_router_ids_are_ones_zenoh_accepts():
    # Zenoh refuses an id written with a leading 0 (a 16th of random 128-bit ids): the router
    # of that host would not start
    for _ in range(400):
        zenoh.Config.from_json5(json.dumps({"id": deploy.zenoh_id(), "mode": "router"}))
