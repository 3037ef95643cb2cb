"""deploy.write_hosts: one router per host, the spokes connected to the hub, each router holding the
credentials and grants of its own host's principals only, the neighbour router allowed the run's
keys (the swarm on them runs in test_multihost.py)."""

import json
import stat

import pytest
import zenoh

from gridswarm.app import deploy
from gridswarm.bridge.session import open_session
from gridswarm.errors import InputError, RunError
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
    assert c["connect"]["endpoints"] == ["tcp/127.0.0.1:7450"] == [dep.endpoint("agent-DG6")]
    assert c["transport"]["auth"]["usrpwd"]["user"] == "agent-DG6"
    assert c["timestamping"]["enabled"]["client"] is True  # link delays are timed from the put
    for f in dep.folder.rglob("*"):
        if f.is_file() and f.name != "hosts.json" and f.suffix != ".crt":  # certificates are public
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    m = json.loads((dep.folder / "hosts.json").read_text())
    assert m["hub"] == "a" and [h["name"] for h in m["hosts"]] == ["a", "b", "c"]


@pytest.mark.slow
def test_the_hub_link_over_tls(tmp_path):
    """tls=True: the hub listens with a server certificate for its address and loopback, the
    spokes' routers and the hub's processes verify it against the deployment's CA, passwords stay
    the clients' credentials; the spokes' own processes stay on plain loopback."""
    from cryptography import x509

    dep = deploy.write_hosts(load_scenario("default"), tmp_path, "R", HOSTS, 7450, tls=True)
    hub, b = _json5(dep.router_config("a")), _json5(dep.router_config("b"))
    assert hub["listen"]["endpoints"] == ["tls/0.0.0.0:7450"] == [dep.router_listen("a")]
    assert b["connect"]["endpoints"] == ["tls/10.0.0.1:7450"] and b["listen"]["endpoints"] == ["tcp/127.0.0.1:7450"]
    certs = dep.folder / "a" / "certs"
    assert hub["transport"]["link"]["tls"]["listen_certificate"] == str((certs / "router.crt").resolve())
    assert stat.S_IMODE((certs / "router.key").stat().st_mode) == 0o600
    spoke_ca = dep.folder / "b" / "certs" / "ca.crt"
    assert b["transport"]["link"]["tls"]["root_ca_certificate"] == str(spoke_ca.resolve())
    assert spoke_ca.read_bytes() == (certs / "ca.crt").read_bytes()
    assert not (spoke_ca.parent / "router.key").exists()  # the hub's key stays on the hub
    cert = x509.load_pem_x509_certificate((certs / "router.crt").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in names.get_values_for_type(x509.IPAddress)} == {"10.0.0.1", "127.0.0.1"}
    plant, dg6 = _json5(dep.client_config("plant")), _json5(dep.client_config("agent-DG6"))
    assert plant["connect"]["endpoints"] == ["tls/127.0.0.1:7450"] == [dep.endpoint("plant")]
    assert plant["transport"]["link"]["tls"]["root_ca_certificate"] == str((certs / "ca.crt").resolve())
    assert plant["transport"]["auth"]["usrpwd"]["user"] == "plant"
    assert dg6["connect"]["endpoints"] == ["tcp/127.0.0.1:7450"] and "link" not in dg6["transport"]
    assert json.loads((dep.folder / "hosts.json").read_text())["tls"] is True
    for cfg in (hub, b, plant):  # Zenoh takes the files as they are
        zenoh.Config.from_json5(json.dumps(cfg))


@pytest.mark.zenoh
@pytest.mark.slow
def test_the_hub_speaks_only_tls_with_its_own_certificate(tmp_path):
    """A real hub router from write_hosts(tls=True): its own process connects over TLS with the
    deployment's CA; not over plain TCP to the same port, nor with the CA of another deployment
    (the same password: the certificate is what fails)."""
    from conftest import zenoh_router

    hosts = [deploy.Host("a", "127.0.0.1", ("plant",)), deploy.Host("b", "127.0.0.2", ("bridge",))]
    dep = deploy.write_hosts(load_scenario("default"), tmp_path / "one", "R", hosts, tls=True)
    other = deploy.write_hosts(load_scenario("default"), tmp_path / "other", "R", hosts, tls=True)
    wrong_ca = _json5(dep.client_config("plant"))
    wrong_ca["transport"]["link"]["tls"]["root_ca_certificate"] = str(other.folder / "a" / "certs" / "ca.crt")
    (tmp_path / "wrong_ca.json5").write_text(json.dumps(wrong_ca))
    with zenoh_router("tls", dep.router_config("a"), "R") as ep:
        with open_session(ep, path=dep.client_config("plant")) as s:
            assert s.info.routers_zid()
        with pytest.raises(RunError, match="cannot reach"):
            open_session(ep.replace("tls/", "tcp/"), path=dep.client_config("plant"))
        with pytest.raises(RunError, match="cannot reach"):
            open_session(ep, path=tmp_path / "wrong_ca.json5")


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


def test_a_host_added_later_keeps_the_ca(tmp_path):
    """The CA is kept in out/ca/, outside every host's folder; writing the deployment again with
    one more host keeps it and the hub's certificate, so the new host's ca.crt is the one the
    others have."""
    from cryptography import x509

    sc = load_scenario("default")
    first = [HOSTS[0], deploy.Host("b", "10.0.0.2", tuple(f"agent-DG{i}" for i in range(1, 8)))]
    dep = deploy.write_hosts(sc, tmp_path, "R", first, tls=True)
    hub_cert = (dep.folder / "a" / "certs" / "router.crt").read_bytes()
    key = tmp_path / "ca" / "ca.key"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    assert not list(dep.folder.rglob("ca.key"))  # no host's folder holds it
    dep = deploy.write_hosts(sc, tmp_path, "R", HOSTS, tls=True)
    assert (dep.folder / "a" / "certs" / "router.crt").read_bytes() == hub_cert
    ca = x509.load_pem_x509_certificate((tmp_path / "ca" / "ca.crt").read_bytes())
    for h in "abc":
        assert (dep.folder / h / "certs" / "ca.crt").read_bytes() == (tmp_path / "ca" / "ca.crt").read_bytes()
    x509.load_pem_x509_certificate(hub_cert).verify_directly_issued_by(ca)
