"""The generated deployment: the shipped files are `gridswarm deploy`'s output, every compose service
runs a valid gridswarm command with only its own key, the access control grants only what each role
needs, and a process's endpoint wins over its configuration file; the deployment's CA is kept (0600,
outside what goes to a host) and signs what a later `deploy --force` adds, and a deployment is not
overwritten without --force. Running it over TLS with attacks is test_security.py; the compose
file's start order and run folders are test_docker.py."""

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
            f"deploy/{rel} is out of date: run `gridswarm deploy default --out . --cert-root /certs --force`"
        )
    assert (ROOT / "docker-compose.yml").read_text() == (tmp_path / "docker-compose.yml").read_text()


def test_compose_services_run_valid_commands_with_their_own_key_only(default):
    services = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    agents = default.system.gfr.names
    assert {"router", "recorder", "bridge", "plant", "operator"} | {f"agent-{a.lower()}" for a in agents} == set(
        services
    )
    verbs = dict(router="router", recorder="record", bridge="bridge", plant="plant", operator="links")
    for name, svc in services.items():
        assert svc["image"] == "gridswarm:latest"
        keys = [v for v in svc["volumes"] if ".key:" in v]
        principal = Path(svc["environment"]["GS_ZENOH_CONFIG"]).stem
        assert keys == [f"./certs/{principal}.key:/certs/{principal}.key:ro"]
        assert name == principal.lower()
        args = parser().parse_args(svc["command"])
        assert args.verb == verbs.get(name, "agent") and args.run == "demo"
        assert args.endpoint == ("tls/0.0.0.0:7447" if name == "router" else "tls/router:7447")
        if args.verb == "agent":
            assert principal == f"agent-{args.dg}"
    assert not any("ca.key" in v for svc in services.values() for v in svc["volumes"])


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


def _cert(path):
    from cryptography import x509

    return x509.load_pem_x509_certificate(path.read_bytes())


def test_the_ca_is_kept_and_signs_what_a_later_deploy_adds(tmp_path):
    """The first --certs makes the CA in DIR/ca (key 0600), never in certs/ (what the hosts and
    the containers get); a later deploy --force with two more converters keeps the CA and every
    certificate byte for byte and issues the new ones from the same CA; a new router address
    re-issues the router's certificate only; a new CA, all of them."""
    from cryptography import x509

    two, four = load_scenario("ch4_two_dg"), load_scenario("ch4_four_dg")
    deploy.write(two, tmp_path, "r", "tls/router:7447", "tls", certs=True, compose=True)
    ca_dir, certs = tmp_path / "ca", tmp_path / "certs"
    assert stat.S_IMODE(os.stat(ca_dir / "ca.key").st_mode) == 0o600 and stat.S_IMODE(os.stat(ca_dir).st_mode) == 0o700
    assert not [p for p in tmp_path.rglob("ca.key") if p.parent != ca_dir]
    assert (certs / "ca.crt").read_bytes() == (ca_dir / "ca.crt").read_bytes()
    before = {p.name: p.read_bytes() for p in certs.iterdir()}
    assert "agent-DG3.crt" not in before

    deploy.write(four, tmp_path, "r", "tls/router:7447", "tls", certs=True, compose=True)
    after = {p.name: p.read_bytes() for p in certs.iterdir()}
    assert {n: after[n] for n in before} == before  # the hosts already set up keep their files
    ca = _cert(ca_dir / "ca.crt")
    for dg in ("DG3", "DG4"):
        new = _cert(certs / f"agent-{dg}.crt")
        new.verify_directly_issued_by(ca)
        assert new.subject.rfc4514_string() == f"CN=gridswarm-agent-{dg}"
        assert stat.S_IMODE(os.stat(certs / f"agent-{dg}.key").st_mode) == 0o600
    assert "agent-DG4" in (tmp_path / "deploy" / "router.json5").read_text()

    deploy.write(four, tmp_path, "r", "tls/10.0.0.9:7447", "tls", certs=True)
    moved = {p.name: p.read_bytes() for p in certs.iterdir()}
    assert sorted(n for n in after if moved[n] != after[n]) == ["router.crt", "router.key"]
    router = _cert(certs / "router.crt")
    router.verify_directly_issued_by(ca)
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "10.0.0.9" in {str(ip) for ip in names.get_values_for_type(x509.IPAddress)}

    ca_dir.rename(tmp_path / "old-ca")  # a CA replaced: every certificate issued again, by the new one
    deploy.write(four, tmp_path, "r", "tls/10.0.0.9:7447", "tls", certs=True)
    ca = _cert(ca_dir / "ca.crt")
    for name in moved:
        assert (certs / name).read_bytes() != moved[name], name
        if name.endswith(".crt"):
            _cert(certs / name).verify_directly_issued_by(ca)


def test_an_existing_deployment_is_not_overwritten(default, tmp_path, capsys):
    from gridswarm.app.cli import main

    out = tmp_path / "dep"
    assert main(["deploy", "default", "--out", str(out), "--certs"]) == 0
    key = (tmp_path / "dep" / "ca" / "ca.key").read_bytes()
    capsys.readouterr()
    assert main(["deploy", "default", "--out", str(out), "--certs"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds a deployment already" in err and "--force" in err
    assert main(["deploy", "default", "--out", str(out), "--certs", "--force"]) == 0
    assert (out / "ca" / "ca.key").read_bytes() == key
    with pytest.raises(InputError, match="--force"):
        deploy.write(default, out, "demo", "tls/router:7447", "tls", overwrite=False)
