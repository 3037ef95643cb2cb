"""The generated deployment: the shipped files are `gridswarm deploy`'s output, every compose service
runs a valid gridswarm command with only its own key, the access control grants only what each role
needs, and a process's endpoint wins over its configuration file. Running it over TLS with attacks
is test_security.py."""

import json
import os
import stat
from pathlib import Path

import pytest
import yaml
import zenoh

from gridswarm.app import deploy
from gridswarm.app.cli import parser
from gridswarm.bridge.access import access_control, grants
from gridswarm.bridge.session import config
from gridswarm.errors import InputError
from gridswarm.scenario import load_scenario, resolve_scenario

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def default():
    return load_scenario(resolve_scenario("default"))


def test_shipped_files_are_the_generated_ones(default, tmp_path):
    deploy.write(default, tmp_path, "demo", "tls/router:7447", "tls", cert_root="/certs", compose=True)
    files = lambda root: sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())
    shipped = files(ROOT / "deploy")
    assert shipped == files(tmp_path / "deploy")
    for rel in shipped:
        assert (ROOT / "deploy" / rel).read_text() == (tmp_path / "deploy" / rel).read_text(), (
            f"deploy/{rel} is out of date: run `gridswarm deploy default --out . --cert-root /certs`"
        )
    assert (ROOT / "docker-compose.yml").read_text() == (tmp_path / "docker-compose.yml").read_text()


def test_compose_services_run_valid_commands_with_their_own_key_only(default):
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    agents = default.system.gfr.names
    assert {"router", "recorder", "bridge", "plant"} | {f"agent-{a.lower()}" for a in agents} == set(services)
    for name, svc in services.items():
        keys = [v for v in svc["volumes"] if ".key:" in v]
        principal = "router" if name == "router" else Path(svc["environment"]["GS_ZENOH_CONFIG"]).stem
        assert keys == [f"./certs/{principal}.key:/certs/{principal}.key:ro"]
        if name == "router":
            assert svc["image"].startswith("eclipse/zenoh")
            continue
        args = parser().parse_args(svc["command"])
        assert args.verb in ("record", "bridge", "agent", "plant") and args.run == "demo"
        assert args.endpoint == "tls/router:7447"
        assert name == principal.lower()
        if args.verb == "agent":
            assert principal == f"agent-{args.dg}"


def test_configs_parse_with_tls_access_control_and_no_scouting():
    router = zenoh.Config.from_file(str(ROOT / "deploy" / "router.json5"))
    assert json.loads(router.get_json("access_control/enabled")) is True
    assert json.loads(router.get_json("access_control/default_permission")) == "deny"
    assert json.loads(router.get_json("transport/link/tls/enable_mtls")) is True
    for path in (ROOT / "deploy" / "clients").glob("*.json5"):
        client = zenoh.Config.from_file(str(path))
        assert json.loads(client.get_json("connect/endpoints")) == ["tls/router:7447"]
        assert json.loads(client.get_json("scouting/multicast/enabled")) is False
        assert json.loads(client.get_json("transport/link/tls/connect_certificate")) == f"/certs/{path.stem}.crt"


def allowed(acl: dict, principal: str, flow: str, message: str) -> set[str]:
    ids = next(p["rules"] for p in acl["policies"] if p["subjects"] == [principal])
    return {
        k
        for r in acl["rules"]
        if r["id"] in ids and flow in r["flows"] and message in r["messages"]
        for k in r["key_exprs"]
    }


def test_least_privilege():
    g = grants(["DG1", "DG2"], has_dso=True)
    acl = access_control("r", g, {p: p for p in g}, "usernames")
    puts = {p: allowed(acl, p, "ingress", "put") for p in g}
    assert puts["agent-DG2"] == {"gs/r/plant/cmd/DG2", "gs/r/agent/DG2/*", "gs/r/events/agent/DG2"}
    assert puts["plant"] >= {"gs/r/plant/meas/*", "gs/r/plant/clock"}
    assert puts["viewer"] == {"gs/r/events/viewer/viewer"}  # the live view only watches
    assert allowed(acl, "viewer", "ingress", "declare_subscriber") == {"gs/r/**", "gs/r/control"}
    assert not allowed(acl, "viewer", "ingress", "query") and not allowed(acl, "viewer", "ingress", "declare_queryable")
    writers = lambda key: {p for p, keys in puts.items() if key in keys}
    assert writers("gs/r/control") == {"launcher", "operator"}
    assert writers("gs/r/link/*/*") == {"bridge"}
    queries = {p: allowed(acl, p, "ingress", "query") for p in g}
    assert {p for p, k in queries.items() if "gs/r/plant/breaker" in k} == {"dso", "operator"}
    assert {p for p, k in queries.items() if "gs/r/admin/links" in k} == {"operator"}
    serves = {p: allowed(acl, p, "ingress", "declare_queryable") for p in g}
    assert {p for p, k in serves.items() if k} == {"plant", "bridge"}
    tokens = {p: allowed(acl, p, "ingress", "liveliness_token") for p in g}
    assert tokens["agent-DG1"] == {"gs/r/alive/agent/DG1"}
    assert allowed(acl, "agent-DG2", "egress", "put") == {
        "gs/r/plant/meas/DG2",
        "gs/r/bridge/tick/DG2",
        "gs/r/link/*/DG2",
        "gs/r/control",
    }


def test_local_deployment_secrets_are_private(default, tmp_path):
    dep = deploy.write(default, tmp_path, "r", "tcp/127.0.0.1:7000", "usrpwd")
    for path in [dep.folder / "users.txt", *(dep.folder / "clients").glob("*.json5")]:
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    users = dict(line.split(":") for line in (dep.folder / "users.txt").read_text().splitlines())
    assert set(users) == set(dep.principals) and len(set(users.values())) == len(users)
    assert deploy.Deployment.load(tmp_path) == dep


def test_bad_deployment_input_is_named(default, tmp_path):
    with pytest.raises(InputError, match="tls/"):
        deploy.write(default, tmp_path, "r", "tcp/127.0.0.1:7000", "tls")
    with pytest.raises(InputError, match="endpoint 'router:7447'"):
        deploy.write(default, tmp_path, "r", "router:7447", "tls")
    with pytest.raises(InputError, match="not a gridswarm deployment"):
        deploy.Deployment.load(tmp_path / "nothing")


def test_the_given_endpoint_wins_over_the_file(tmp_path, monkeypatch):
    path = tmp_path / "c.json5"
    path.write_text('{ mode: "router", connect: { endpoints: ["tcp/10.0.0.1:1"] } }')
    monkeypatch.setenv("GS_ZENOH_CONFIG", str(path))
    c = config("client", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(c.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("mode")) == "client"
