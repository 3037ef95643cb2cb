"""docker-compose.yml and the Zenoh deployment files: no Docker engine here, so check what can be
checked: the YAML, that every service's command is a valid gridswarm invocation, the Zenoh configs."""

import json
from pathlib import Path

import yaml
import zenoh

from gridswarm.app.cli import parser
from gridswarm.scenario import load_scenario, resolve_scenario

ROOT = Path(__file__).resolve().parents[2]


def test_compose_services_run_valid_gridswarm_commands():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    agents = load_scenario(resolve_scenario("default")).system.gfr.names
    assert {"router", "recorder", "bridge", "plant"} | {f"agent-{a.lower()}" for a in agents} == set(services)
    for name, svc in services.items():
        if name == "router":
            assert svc["image"].startswith("eclipse/zenoh")
            continue
        args = parser().parse_args(svc["command"])
        assert args.verb in ("record", "bridge", "agent", "plant") and args.run == "demo"
        assert svc["environment"]["GS_ZENOH_CONFIG"].startswith("/deploy/")
        if args.verb == "agent":
            assert name == f"agent-{args.dg.lower()}"


def test_zenoh_deployment_configs_parse():
    router = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-router.json5"))
    client = zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-client.json5"))
    assert json.loads(router.get_json("access_control/enabled")) is True
    assert json.loads(router.get_json("access_control/default_permission")) == "deny"
    for cfg, key in ((router, "listen/endpoints"), (client, "connect/endpoints")):
        assert all(e.startswith("tls/") for e in json.loads(cfg.get_json(key)))
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
