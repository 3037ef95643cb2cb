"""``gridswarm deploy``: the Zenoh configuration of a run, generated from its scenario.

One function writes every deployment, so the files a local run uses, the ones a test runs over TLS
and the shipped ``docker-compose.yml`` + ``deploy/`` cannot drift apart:

* ``deploy/router.json5``: the router. It listens on one endpoint, authenticates every client and
  enforces the access control of ``gridswarm.bridge.access`` (deny by default, one grant per
  principal).
* ``deploy/clients/<principal>.json5``: one per process identity, with the project's session
  settings and its own credentials. A process reads it through ``GS_ZENOH_CONFIG``.
* ``deploy/deployment.json``: the manifest (run, endpoint, authentication, principals).
* With TLS, ``certs/``: a CA and one certificate per principal (``--certs``); the common name
  names the principal. With user/password (the local run's mode), ``deploy/users.txt``: one
  random secret per principal. Secrets and keys are written 0600.
* ``docker-compose.yml``: one service per process, each mounting only its own key.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from gridswarm.bridge.access import ROUTER_PREFIX, access_control, grants, json5_text, router_rules
from gridswarm.bridge.session import DEFAULTS
from gridswarm.errors import InputError
from gridswarm.scenario import Scenario

CN_PREFIX = "gridswarm-"
ROUTER_IMAGE = "eclipse/zenoh:1.10.2"
CONTAINER_CERTS = "/certs"  # where the compose services mount their certificates
AUTH = ("tls", "usrpwd")


@dataclass(frozen=True)
class Deployment:
    """A written deployment: where its files are and what they say."""

    folder: Path  # the deploy/ folder
    run: str
    endpoint: str  # where clients connect
    listen: str  # where the router listens
    auth: str  # "tls" or "usrpwd"
    principals: tuple[str, ...]

    @property
    def router_config(self) -> Path:
        return self.folder / "router.json5"

    def client_config(self, principal: str) -> Path:
        if principal not in self.principals:
            raise InputError(f"{self.folder}: the deployment has no principal {principal!r}")
        return self.folder / "clients" / f"{principal}.json5"

    @classmethod
    def load(cls, folder: Path) -> Deployment:
        """The deployment in ``folder`` (a deploy/ folder, or one that holds deploy/)."""
        folder = Path(folder)
        if (folder / "deploy" / "deployment.json").is_file():
            folder = folder / "deploy"
        path = folder / "deployment.json"
        try:
            m = json.loads(path.read_text())
            return cls(folder, m["run"], m["endpoint"], m["listen"], m["auth"], tuple(m["principals"]))
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{path}: not a gridswarm deployment ({exc})") from None


def _host_port(endpoint: str) -> tuple[str, str, int]:
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    if proto not in ("tcp", "tls") or not host or not port.isdigit():
        raise InputError(f"endpoint {endpoint!r} must be tcp/<host>:<port> or tls/<host>:<port>")
    return proto, host, int(port)


def default_listen(endpoint: str) -> str:
    """Where the router listens for clients that connect to ``endpoint``: the address itself when
    it is an IP address, every interface on its port when it is a host name."""
    proto, host, port = _host_port(endpoint)
    try:
        ipaddress.ip_address(host)
        return endpoint
    except ValueError:
        return f"{proto}/0.0.0.0:{port}"


def write(
    sc: Scenario,
    out: Path,
    run: str,
    endpoint: str,
    auth: str,
    listen: str | None = None,
    cert_root: str | None = None,
    certs: bool = False,
    compose: bool = False,
) -> Deployment:
    """Write the deployment of ``sc`` under ``out`` (``out/deploy/``, ``out/certs/``,
    ``out/docker-compose.yml``); ``cert_root`` is where the processes find the certificates
    (default: ``out/certs``)."""
    if auth not in AUTH:
        raise InputError(f"authentication {auth!r} must be one of {', '.join(AUTH)}")
    proto, host, _ = _host_port(endpoint)
    if (proto == "tls") != (auth == "tls"):
        raise InputError(f"endpoint {endpoint!r}: TLS needs a tls/ endpoint, user/password a tcp/ one")
    swarm = sc.needs_swarm()
    has_dso = sc.sync is not None or sc.blackstart is not None
    g = grants(list(swarm.agents), has_dso)
    out = Path(out)
    folder = out / "deploy"
    try:
        (folder / "clients").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write there ({exc.strerror})") from None
    dep = Deployment(folder, run, endpoint, listen or default_listen(endpoint), auth, tuple(g))
    root = cert_root or str((out / "certs").resolve())
    if auth == "tls":
        subjects = {p: CN_PREFIX + p for p in g}
        router_auth = {"link": {"tls": _tls(root, "router", "listen")}}
        client_auth = {p: {"link": {"tls": _tls(root, p, "connect")}} for p in g}
        if certs:
            write_certs(out / "certs", [*g, "router"], [host, "localhost", "127.0.0.1"])
    else:
        subjects = {p: p for p in g}
        words = {p: secrets.token_urlsafe(24) for p in g}
        write_private(folder / "users.txt", "".join(f"{p}:{w}\n" for p, w in words.items()))
        router_auth = {"auth": {"usrpwd": {"dictionary_file": str((folder / "users.txt").resolve())}}}
        client_auth = {p: {"auth": {"usrpwd": {"user": p, "password": words[p]}}} for p in g}
    acl = access_control(run, g, subjects, "cert_common_names" if auth == "tls" else "usernames")
    router = {"mode": "router", "listen": {"endpoints": [dep.listen]}, "transport": router_auth, "access_control": acl}
    (folder / "router.json5").write_text(
        json5_text(
            _with_defaults(router),
            f"Zenoh router of run {run!r} ({sc.name}), written by `gridswarm deploy`: deny by default,\n"
            "each principal may use only its own keys (docs/security.md).",
        )
    )
    for p in g:
        client = {"mode": "client", "connect": {"endpoints": [endpoint]}, "transport": client_auth[p]}
        text = json5_text(_with_defaults(client), f"Zenoh client of {p} in run {run!r}, written by `gridswarm deploy`.")
        path = folder / "clients" / f"{p}.json5"
        write_private(path, text) if auth == "usrpwd" else path.write_text(text)
    manifest = dict(run=run, endpoint=endpoint, listen=dep.listen, auth=auth, principals=list(g), scenario=sc.name)
    (folder / "deployment.json").write_text(json.dumps(manifest, indent=2) + "\n")
    if compose:
        (out / "docker-compose.yml").write_text(compose_text(sc, dep, has_dso, root))
    return dep


def _with_defaults(cfg: dict) -> dict:
    """``cfg`` with the project's session settings (``bridge.session.DEFAULTS``) merged in."""
    for path, value in DEFAULTS.items():
        node = cfg
        *parents, leaf = path.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return cfg


def _tls(root: str, name: str, side: str) -> dict:
    return {
        "root_ca_certificate": f"{root}/ca.crt",
        f"{side}_private_key": f"{root}/{name}.key",
        f"{side}_certificate": f"{root}/{name}.crt",
        "enable_mtls": True,
    }


def write_private(path: Path, text: str) -> None:
    """Write ``text`` readable by this user only (created 0600, never world-readable on the way)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def write_certs(folder: Path, names: list[str], hosts: list[str]) -> None:
    """A CA and one key + certificate per name (common name ``gridswarm-<name>``; the router's
    also valid for ``hosts``). The CA's key is not kept: a new deployment gets a new CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    valid = dict(not_valid_before=now - datetime.timedelta(hours=1), not_valid_after=now + datetime.timedelta(days=365))
    name = lambda cn: x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder(subject_name=name(CN_PREFIX + "ca"), issuer_name=name(CN_PREFIX + "ca"), **valid)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    (folder / "ca.crt").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    sans: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    for n in names:
        key = ec.generate_private_key(ec.SECP256R1())
        usage = ExtendedKeyUsageOID.SERVER_AUTH if n == "router" else ExtendedKeyUsageOID.CLIENT_AUTH
        b = (
            x509.CertificateBuilder(subject_name=name(CN_PREFIX + n), issuer_name=ca.subject, **valid)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        )
        if n == "router":
            b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        (folder / f"{n}.crt").write_bytes(b.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM))
        pem = key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        write_private(folder / f"{n}.key", pem.decode())


def role_commands(sc: Scenario, run: str, endpoint: str, mode: str, has_dso: bool) -> dict[str, list[str]]:
    """The command line (after ``gridswarm``) of every process of a deployed run, by principal."""
    common = ["--run", run, "--endpoint", endpoint]
    scenario = str(sc.name)
    cmds = {
        "recorder": ["record", *common, "--out", "/runs/run.mcap", "--scenario", scenario],
        "bridge": ["bridge", scenario, *common, "--mode", mode, "--seed", "0"],
    }
    for dg in sc.needs_swarm().agents:
        cmds[f"agent-{dg}"] = ["agent", scenario, "--dg", dg, *common, "--mode", mode]
    if has_dso:
        cmds["dso"] = ["dso", scenario, *common, "--mode", mode]
    cmds["plant"] = ["plant", scenario, *common, "--mode", mode, "--scale", "1"]
    return cmds


def compose_text(sc: Scenario, dep: Deployment, has_dso: bool, cert_root: str) -> str:
    """docker-compose.yml: the router image with router.json5, one gridswarm service per process,
    each given its own client configuration and only its own key."""
    lines = [
        f"# gridswarm: scenario {sc.name}, run {dep.run!r}, written by `gridswarm deploy` (do not edit: rerun it).",
        "# Build the image with `docker build -t gridswarm .`; create the certificates with",
        f"# `gridswarm deploy {sc.name} --out . --cert-root {cert_root} --certs` (certs/: one key per service).",
        "services:",
        "  router:",
        f"    image: {ROUTER_IMAGE}",
        '    command: ["-c", "/deploy/router.json5"]',
        "    volumes:",
        "      - ./deploy/router.json5:/deploy/router.json5:ro",
        *_cert_mounts("router"),
        f'    ports: ["{_host_port(dep.listen)[2]}:{_host_port(dep.listen)[2]}"]',
    ]
    for p, cmd in role_commands(sc, dep.run, dep.endpoint, "realtime", has_dso).items():
        lines += [
            "",
            f"  {p.lower()}:",
            "    image: gridswarm:latest",
            f"    command: {json.dumps(cmd)}",
            "    environment:",
            f"      GS_ZENOH_CONFIG: /deploy/clients/{p}.json5",
            "    volumes:",
            f"      - ./deploy/clients/{p}.json5:/deploy/clients/{p}.json5:ro",
            *_cert_mounts(p),
            *(["      - ./runs:/runs"] if p == "recorder" else []),
            "    depends_on: [router]",
        ]
    return "\n".join(lines) + "\n"


def _cert_mounts(name: str) -> list[str]:
    return [f"      - ./certs/{f}:{CONTAINER_CERTS}/{f}:ro" for f in ("ca.crt", f"{name}.crt", f"{name}.key")]


# ---------------------------------------------------------------------------- several hosts
@dataclass(frozen=True)
class Host:
    """One host of a deployment on several hosts: its name, the address the other hosts reach it
    at, and the principals (``plant``, ``agent-DG3``, ...) whose processes run on it."""

    name: str
    address: str
    principals: tuple[str, ...]


@dataclass(frozen=True)
class HostsDeployment:
    """A written deployment on several hosts (``write_hosts``)."""

    folder: Path  # deploy/hosts/
    run: str
    hosts: tuple[Host, ...]
    port: int
    tls: bool = False  # the hub's listener speaks TLS (``write_hosts(tls=True)``)

    @property
    def hub(self) -> Host:
        return self.hosts[0]

    def host_of(self, principal: str) -> Host:
        return next(h for h in self.hosts if principal in h.principals)

    def router_config(self, host: str) -> Path:
        return self.folder / host / "router.json5"

    def _proto(self, host: str) -> str:
        return "tls" if self.tls and host == self.hub.name else "tcp"

    def router_listen(self, host: str) -> str:
        """The ``--endpoint`` of the host's router: every interface on the hub, loopback elsewhere."""
        return f"{self._proto(host)}/{'0.0.0.0' if host == self.hub.name else '127.0.0.1'}:{self.port}"

    def client_config(self, principal: str) -> Path:
        return self.folder / self.host_of(principal).name / "clients" / f"{principal}.json5"

    @property
    def hub_endpoint(self) -> str:
        """Where the spokes' routers connect: the hub's address on the network."""
        return f"{self._proto(self.hub.name)}/{self.hub.address}:{self.port}"

    def endpoint(self, principal: str) -> str:
        """Where ``principal``'s process connects: the router of its own host, on loopback (over
        TLS on the hub when the hub's listener is TLS)."""
        return f"{self._proto(self.host_of(principal).name)}/127.0.0.1:{self.port}"


def zenoh_id() -> str:
    """A random Zenoh id (128 bits, hex). Zenoh refuses one written with a leading 0, so the first
    digit is drawn from 1-f."""
    return f"{1 + secrets.randbelow(15):x}{secrets.token_hex(16)[1:]}"


def write_hosts(
    sc: Scenario, out: Path, run: str, hosts: list[Host], port: int = 7447, tls: bool = False
) -> HostsDeployment:
    """A deployment of ``sc`` on several hosts, one Zenoh router per host (user/password), under
    ``out/deploy/hosts/<host>/``: ``router.json5``, ``users.txt`` and ``clients/<principal>.json5``
    for the principals of that host only, and ``out/deploy/hosts/hosts.json`` (the manifest).

    ``tls``: the hub's listener speaks TLS, so what crosses the network between the hosts is
    encrypted and the spokes know the hub by its certificate. A new CA signs one server
    certificate for the hub (valid for its address and loopback; ``<hub>/certs/``: ``ca.crt``,
    ``router.crt``, ``router.key``); every host gets ``certs/ca.crt``, and the spokes' routers and
    the hub's own processes verify the hub against it. Clients still authenticate with their
    passwords, now inside TLS. The spokes' routers keep plain TCP on loopback for their own
    processes.

    The first host is the hub: its router listens on every interface, and every other host's
    router connects to it (a star; the routers route between them). Each process connects to the
    router of its own host on loopback. Access control: every router enforces the grants of its
    own host's principals (``gridswarm.bridge.access``), deny by default. A spoke's router
    authenticates to the hub as principal ``router-<host>`` (the hub's dictionary holds its
    password) and the hub grants it every message on the run's keys; on the spoke, the hub's
    router (which does not authenticate to the connecting side) is told apart by its Zenoh id,
    fixed in its configuration, and granted the same. A principal runs on at most one host; one
    left out (the launcher, the operator) gets no credentials."""
    g = grants(list(sc.needs_swarm().agents), sc.sync is not None or sc.blackstart is not None)
    placed = [p for h in hosts for p in h.principals]
    unknown = sorted(set(placed) - set(g))
    twice = sorted({p for p in placed if placed.count(p) > 1})
    if unknown or twice or len({h.name for h in hosts}) != len(hosts) or not hosts:
        raise InputError(f"hosts: unknown principals {unknown}, placed twice {twice}, or duplicate host names")
    folder = Path(out) / "deploy" / "hosts"
    folder.mkdir(parents=True, exist_ok=True)
    dep = HostsDeployment(folder, run, tuple(hosts), port, tls)
    zid = {h.name: zenoh_id() for h in hosts}
    words = {ROUTER_PREFIX + h.name: secrets.token_urlsafe(24) for h in hosts[1:]}
    hub_certs = folder / hosts[0].name / "certs"
    if tls:
        write_certs(hub_certs, ["router"], [hosts[0].address, "127.0.0.1", "localhost"])
    ca = lambda hf: {"root_ca_certificate": str((hf / "certs" / "ca.crt").resolve())}
    for i, h in enumerate(hosts):
        hf = folder / h.name
        (hf / "clients").mkdir(parents=True, exist_ok=True)
        if tls and i:
            (hf / "certs").mkdir(exist_ok=True)
            (hf / "certs" / "ca.crt").write_bytes((hub_certs / "ca.crt").read_bytes())
        own = {p: g[p] for p in h.principals}
        mine = {p: secrets.token_urlsafe(24) for p in own}
        users = dict(mine, **(words if i == 0 else {}))
        write_private(hf / "users.txt", "".join(f"{u}:{w}\n" for u, w in users.items()))
        acl = access_control(run, own, {p: p for p in own}, "usernames")
        peers = [(ROUTER_PREFIX + o.name, {"usernames": [ROUTER_PREFIX + o.name]}) for o in hosts[1:]] if i == 0 else []
        if i:
            peers = [(ROUTER_PREFIX + hosts[0].name, {"zids": [zid[hosts[0].name]]})]
        for name, match in peers:
            rules = router_rules(run, name)
            acl["rules"] += rules
            acl["subjects"].append({"id": name, **match})
            acl["policies"].append({"rules": [r["id"] for r in rules], "subjects": [name]})
        usrpwd: dict = {"dictionary_file": str((hf / "users.txt").resolve())}
        if i:
            usrpwd.update(user=ROUTER_PREFIX + h.name, password=words[ROUTER_PREFIX + h.name])
        transport: dict = {"auth": {"usrpwd": usrpwd}}
        if tls:
            hub_side = {
                "listen_private_key": str((hub_certs / "router.key").resolve()),
                "listen_certificate": str((hub_certs / "router.crt").resolve()),
            }
            transport["link"] = {"tls": hub_side if i == 0 else ca(hf)}
        router = {
            "id": zid[h.name],
            "mode": "router",
            "listen": {"endpoints": [dep.router_listen(h.name)]},
            "connect": {"endpoints": [] if i == 0 else [dep.hub_endpoint]},
            "transport": transport,
            "access_control": acl,
        }
        text = json5_text(
            _with_defaults(router),
            f"Zenoh router of host {h.name!r} in run {run!r} ({sc.name}), written by `gridswarm deploy`:\n"
            + ("the hub; the other hosts' routers connect here." if i == 0 else f"it connects to {hosts[0].name!r}.")
            + "\nDeny by default; this host's principals their grants, the neighbour router everything.",
        )
        write_private(hf / "router.json5", text)  # holds this router's password to the hub
        for p in own:
            client = {
                "mode": "client",
                "connect": {"endpoints": [dep.endpoint(p)]},
                "transport": {"auth": {"usrpwd": {"user": p, "password": mine[p]}}},
            }
            if tls and i == 0:
                client["transport"]["link"] = {"tls": ca(hf)}
            write_private(
                hf / "clients" / f"{p}.json5",
                json5_text(_with_defaults(client), f"Zenoh client of {p} on host {h.name!r} in run {run!r}."),
            )
    manifest = dict(
        run=run,
        scenario=sc.name,
        port=port,
        tls=tls,
        hub=hosts[0].name,
        hosts=[dict(name=h.name, address=h.address, principals=list(h.principals)) for h in hosts],
    )
    (folder / "hosts.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return dep
