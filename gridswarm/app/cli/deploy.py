"""``gridswarm deploy``: write a run's deployment (Zenoh router and client configurations, access
control, certificates, compose file) into a folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from gridswarm.app.cli.options import scenario_of, verb


def add(sub: argparse._SubParsersAction) -> None:
    de = verb(
        sub,
        "deploy",
        _deploy,
        "write a run's deployment: Zenoh router and client configurations, access control, compose file",
        "Writes DIR/deploy/router.json5 (listener, authentication, access control: deny by default, each\n"
        "process only its own keys), DIR/deploy/clients/<principal>.json5 (one per process, given to it\n"
        "as GS_ZENOH_CONFIG), DIR/deploy/deployment.json and DIR/docker-compose.yml (one service per\n"
        "process, each mounting only its own key); with --certs, DIR/certs/ (one key and certificate per\n"
        "principal, keys 0600, signed by the deployment's CA in DIR/ca: made once, then kept). A DIR that\n"
        "holds a deployment is rewritten only with --force, keeping the CA and the certificates that are\n"
        "still right: that is how a deployment grows. See docs/deployment.md and docs/security.md.",
    )
    de.add_argument("--out", type=Path, required=True, help="folder to write into")
    de.add_argument("--run", default="demo", help="run name: the key prefix gs/<run>/ (default: demo)")
    de.add_argument(
        "--endpoint", default="tls/router:7447", help="where the processes reach the router (default: tls/router:7447)"
    )
    de.add_argument("--listen", help="where the router listens (default: the endpoint's port on every interface)")
    de.add_argument(
        "--cert-root",
        default="/certs",
        help="where the processes find the certificates (default: /certs, where the compose services mount them)",
    )
    de.add_argument(
        "--certs", action="store_true", help="also write the per-principal certificates (the CA too, the first time)"
    )
    de.add_argument(
        "--force",
        action="store_true",
        help="rewrite a deployment already in DIR, keeping its CA and the certificates still right",
    )


def _deploy(args) -> int:
    from gridswarm.app.deploy import write

    sc = scenario_of(args)
    dep = write(
        sc,
        args.out,
        args.run,
        args.endpoint,
        "tls",
        args.listen,
        args.cert_root,
        args.certs,
        compose=True,
        overwrite=args.force,
    )
    print(f"wrote {dep.folder} ({len(dep.principals)} principals: {', '.join(dep.principals)})")
    print(f"run {dep.run!r}: router listens on {dep.listen}, processes connect to {dep.endpoint}")
    return 0
