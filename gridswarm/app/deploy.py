"""``gridswarm deploy``: the Zenoh configuration of a run, generated from its scenario.

One function writes every deployment, so the files a local run uses, the ones a test runs over TLS
and the shipped ``docker-compose.yml`` + ``deploy/`` cannot drift apart:

* ``deploy/router.json5``: the router. It listens on one endpoint, authenticates every client and
  enforces the access control of ``gridswarm.bridge.access`` (deny by default, one grant per
  principal).
* ``deploy/clients/<principal>.json5``: one per process identity, with the project's session
  settings and its own credentials. A process reads it through ``GS_ZENOH_CONFIG``.
* ``deploy/deployment.json``: the manifest (run, endpoint, authentication, principals).
* With TLS, ``certs/``: one certificate per principal (``--certs``), the common name naming the
  principal, signed by the deployment's CA in ``ca/`` (``ca.key``: made once, then kept, never
  mounted or copied to a host; ``certs/ca.crt`` is its public copy). With user/password (the local
  run's mode), ``deploy/users.txt``: one random secret per principal. Secrets and keys are 0600.
* ``docker-compose.yml``: one service per process, each mounting only its own key.

Rewriting a deployment keeps its CA and every certificate that is still right, so a deployment
grows (more converters, another router address) without touching the hosts already set up;
``gridswarm deploy`` rewrites one only with ``--force``.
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
IMAGE = "gridswarm:latest"  # every compose service, the router too (`docker build -t gridswarm .`)
CONTAINER_CERTS = "/certs"  # where the compose services mount their certificates
CONTAINER_RUN = "/tmp/run"  # in the recorder's container: a link to this run's new folder under /runs
AUTH = ("tls", "usrpwd")
CA_DAYS, CERT_DAYS = 3650, 365  # validity of the CA and of the certificates it signs
RENEW_DAYS = 30  # a certificate that expires sooner is issued again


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
    overwrite: bool = True,
) -> Deployment:
    """Write the deployment of ``sc`` under ``out`` (``out/deploy/``, ``out/certs/`` signed by the CA
    in ``out/ca/``, ``out/docker-compose.yml`` and its ``out/runs/``); ``cert_root`` is where the
    processes find the certificates (default: ``out/certs``). ``overwrite=False`` refuses an
    ``out`` that holds a deployment already (``gridswarm deploy`` without ``--force``; the launcher
    rewrites its own when it moves its router to another port)."""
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
    if (folder / "deployment.json").exists() and not overwrite:
        raise InputError(
            f"--out {out} holds a deployment already ({folder / 'deployment.json'}); pass --force to rewrite it, "
            f"keeping its CA ({out / 'ca'}/) and the certificates that are still right"
        )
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
            write_certs(out / "certs", [*g, "router"], [host, "localhost", "127.0.0.1"], out / "ca")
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
        (out / "runs").mkdir(exist_ok=True)  # made by this user, not by Docker as root: the recorder writes there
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


def write_certs(folder: Path, names: list[str], hosts: list[str], ca_folder: Path) -> None:
    """One key + certificate per name in ``folder`` (common name ``gridswarm-<name>``; the router's
    also valid for ``hosts``), signed by the CA in ``ca_folder`` (made there the first time, then
    kept; ``folder`` gets its public ``ca.crt``). A certificate already in ``folder`` that this CA
    signed, for the same names and valid for RENEW_DAYS more, is kept with its key, so a host that
    has its files keeps them."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    now = datetime.datetime.now(datetime.UTC)
    ca, ca_key = _authority(ca_folder, now)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "ca.crt").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    sans: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    until = min(now + datetime.timedelta(days=CERT_DAYS), ca.not_valid_after_utc)
    for n in names:
        wanted = sans if n == "router" else []
        if _kept(folder, n, ca, wanted, now):
            continue
        key = ec.generate_private_key(ec.SECP256R1())
        usage = ExtendedKeyUsageOID.SERVER_AUTH if n == "router" else ExtendedKeyUsageOID.CLIENT_AUTH
        b = (
            x509.CertificateBuilder(
                subject_name=_name(CN_PREFIX + n),
                issuer_name=ca.subject,
                not_valid_before=now - datetime.timedelta(hours=1),
                not_valid_after=until,
            )
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        )
        if wanted:
            b = b.add_extension(x509.SubjectAlternativeName(wanted), critical=False)
        (folder / f"{n}.crt").write_bytes(b.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM))
        pem = key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        write_private(folder / f"{n}.key", pem.decode())


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _authority(folder: Path, now: datetime.datetime):
    """The CA in ``folder`` (its certificate and key): read, or made and written the first time
    (``ca.key`` 0600 in a 0700 folder). One that would expire within RENEW_DAYS is refused."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    crt, key = folder / "ca.crt", folder / "ca.key"
    if crt.exists() or key.exists():
        try:
            ca = x509.load_pem_x509_certificate(crt.read_bytes())
            ca_key = serialization.load_pem_private_key(key.read_bytes(), None)
        except (OSError, ValueError) as exc:
            raise InputError(f"{folder}: not a CA (ca.crt and ca.key): {exc}") from None
        if not isinstance(ca_key, ec.EllipticCurvePrivateKey) or ca_key.public_key() != ca.public_key():
            raise InputError(f"{key} is not the key of {crt}")
        if ca.not_valid_after_utc < now + datetime.timedelta(days=RENEW_DAYS):
            raise InputError(
                f"{crt} expires on {ca.not_valid_after_utc:%Y-%m-%d}: move {folder} away to make a new CA "
                "(every certificate is then issued again)"
            )
        return ca, ca_key
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder(
            subject_name=_name(CN_PREFIX + "ca"),
            issuer_name=_name(CN_PREFIX + "ca"),
            not_valid_before=now - datetime.timedelta(hours=1),
            not_valid_after=now + datetime.timedelta(days=CA_DAYS),
        )
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    pem = ca_key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    write_private(key, pem.decode())
    crt.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    return ca, ca_key


def _kept(folder: Path, name: str, ca, sans: list, now: datetime.datetime) -> bool:
    """Whether ``folder`` holds a certificate and key for ``name`` that can stay: signed by ``ca``,
    for this common name and exactly these subject alternative names, its key's, and valid for
    RENEW_DAYS more."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization

    try:
        cert = x509.load_pem_x509_certificate((folder / f"{name}.crt").read_bytes())
        key = serialization.load_pem_private_key((folder / f"{name}.key").read_bytes(), None)
        cert.verify_directly_issued_by(ca)
    except (OSError, ValueError, TypeError, InvalidSignature):
        return False
    try:
        alt = list(cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value)
    except x509.ExtensionNotFound:
        alt = []
    return (
        cert.subject == _name(CN_PREFIX + name)
        and key.public_key() == cert.public_key()
        and set(alt) == set(sans)
        and cert.not_valid_after_utc >= now + datetime.timedelta(days=RENEW_DAYS)
    )


def role_commands(sc: Scenario, dep: Deployment, mode: str, has_dso: bool) -> dict[str, list[str]]:
    """The command line (after ``gridswarm``) of every process of a deployed run, by principal, in
    start order: the router, the recorder (into CONTAINER_RUN, until the run's end), the roles, the
    plant."""
    common = ["--run", dep.run, "--endpoint", dep.endpoint]
    scenario = str(sc.name)
    cmds = {
        "router": ["router", "--run", dep.run, "--endpoint", dep.listen],
        "recorder": ["record", *common, "--out", f"{CONTAINER_RUN}/run.mcap", "--scenario", scenario, "--until-end"],
        "bridge": ["bridge", scenario, *common, "--mode", mode, "--seed", "0"],
    }
    for dg in sc.needs_swarm().agents:
        cmds[f"agent-{dg}"] = ["agent", scenario, "--dg", dg, *common, "--mode", mode]
    if has_dso:
        cmds["dso"] = ["dso", scenario, *common, "--mode", mode]
    cmds["plant"] = ["plant", scenario, *common, "--mode", mode, "--scale", "1"]
    return cmds


def compose_text(sc: Scenario, dep: Deployment, has_dso: bool, cert_root: str) -> str:
    """docker-compose.yml: one service of the gridswarm image per process, each given its own Zenoh
    configuration and only its own key. The router is healthy when its port takes connections, the
    recorder when its file is open (it has subscribed by then); every role starts after both, so
    the recording holds the run from its start. Each start of the recorder makes a new folder
    ``runs/<run>-<UTC time>/`` (``$`` doubled: compose's escape). A plain ``up`` returns once the
    run is over: the roles end with the plant, the recorder (``--until-end``) after them, its file
    finished; ``up`` does not wait for the router (``attach: false``), which stays up for the next
    ``up`` until ``down``. The operator (profile ``operator``, not started by ``up``) runs
    ``gridswarm links`` on the run."""
    port = _host_port(dep.listen)[2]
    new_folder = (
        f'run=/runs/{dep.run}-$$(date -u +%Y%m%d-%H%M%S) && mkdir "$$run" '
        f'&& ln -sfn "$$run" {CONTAINER_RUN} && exec gridswarm "$$@"'
    )
    started = ["    depends_on:", *(f"      {s}: {{condition: service_healthy}}" for s in ("router", "recorder"))]
    header = [
        f"# gridswarm: scenario {sc.name}, run {dep.run!r}, written by `gridswarm deploy` (do not edit: rerun it).",
        "# Image: docker build --build-arg UID=$(id -u) --build-arg GID=$(id -g) -t gridswarm .",
        f"# Certificates: gridswarm deploy {sc.name} --out . --cert-root {cert_root} --certs --force (the CA: ca/)",
        f"# Run: docker compose up: it returns once the run is over (recording: runs/{dep.run}-<UTC time>/run.mcap);",
        "# the router stays up for the next run (docker compose down ends it).",
        f"# The router's port {port} is published on 127.0.0.1 only (GS_PUBLISH=0.0.0.0: on every interface).",
        f"# Links: docker compose run --rm operator links show --run {dep.run} --endpoint {dep.endpoint}",
        "# More in docs/deployment.md.",
        "services:",
    ]
    services = []
    for p, cmd in role_commands(sc, dep, "realtime", has_dso).items():
        head, tail = [], started
        if p == "router":
            test = ["CMD", "python", "-c", f"import socket; socket.create_connection(('127.0.0.1', {port}), 1).close()"]
            head = ["    attach: false"]  # `up` waits for the attached services only: the run's, not the router
            tail = [f'    ports: ["${{GS_PUBLISH:-127.0.0.1}}:{port}:{port}"]', *_healthcheck(test)]
        elif p == "recorder":
            head = [f"    entrypoint: {json.dumps(['sh', '-c', new_folder, 'gridswarm'])}"]
            tail = [
                "      - ./runs:/runs",
                *_healthcheck(["CMD", "test", "-f", f"{CONTAINER_RUN}/run.mcap"]),
                "    depends_on:",
                "      router: {condition: service_healthy}",
            ]
        services.append(_service(p, cmd, head, tail))
    links = ["links", "show", "--run", dep.run, "--endpoint", dep.endpoint]
    services.append(_service("operator", links, ['    profiles: ["operator"]'], []))
    return "\n".join(header) + "\n" + "\n\n".join("\n".join(s) for s in services) + "\n"


def _service(principal: str, command: list[str], head: list[str], tail: list[str]) -> list[str]:
    """The lines of the compose service of ``principal``: ``head`` before its command, ``tail``
    after its mounts (more mounts first)."""
    config = "router.json5" if principal == "router" else f"clients/{principal}.json5"
    return [
        f"  {principal.lower()}:",
        f"    image: {IMAGE}",
        *head,
        f"    command: {json.dumps(command)}",
        "    environment:",
        f"      GS_ZENOH_CONFIG: /deploy/{config}",
        "    volumes:",
        f"      - ./deploy/{config}:/deploy/{config}:ro",
        *(f"      - ./certs/{f}:{CONTAINER_CERTS}/{f}:ro" for f in ("ca.crt", f"{principal}.crt", f"{principal}.key")),
        *tail,
    ]


def _healthcheck(test: list[str]) -> list[str]:
    return ["    healthcheck:", f"      test: {json.dumps(test)}", "      interval: 1s", "      retries: 120"]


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
    encrypted and the spokes know the hub by its certificate. The deployment's CA (``out/ca/``,
    outside every host's folder: made the first time, then kept) signs one server certificate for
    the hub (valid for its address and loopback; ``<hub>/certs/``: ``ca.crt``, ``router.crt``,
    ``router.key``, kept while right: ``write_certs``); every host gets ``certs/ca.crt``, and the
    spokes' routers and the hub's own processes verify the hub against it. Clients still
    authenticate with their passwords, now inside TLS. The spokes' routers keep plain TCP on loopback for their own
    processes.

    The first host is the hub: its router listens on every interface, and every other host's
    router connects to it (a star; the routers route between them). Each process connects to the
    router of its own host on loopback. Access control: every router enforces the grants of its
    own host's principals (``gridswarm.bridge.access``), deny by default. A spoke's router
    authenticates to the hub as principal ``router-<host>`` (the hub's dictionary holds its
    password) and the hub grants it every message on the run's keys; on the spoke, the hub's
    router (which does not authenticate to the connecting side) is told apart by its Zenoh id,
    fixed in its configuration, and granted the same. A principal runs on at most one host; one
    left out (the launcher, the operator) gets no credentials. Written again into the same ``out``
    (one more host), the passwords are new, the CA and the hub's certificate are not."""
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
        write_certs(hub_certs, ["router"], [hosts[0].address, "127.0.0.1", "localhost"], Path(out) / "ca")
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
