"""gridswarm: decentralised multi-agent control of converter-based microgrids.

One namespace, four layers, each importing only the layers below it (tests/test_layers.py):

1. models and laws: ``gridswarm.plant`` (network, devices, power flow, integrators, linear
   analysis), ``gridswarm.agents`` (control laws), ``gridswarm.dso`` (restoration plan logic),
   ``gridswarm.scenario`` (scenario files, swarm settings included). No Zenoh, no message type,
   no process.
2. wire: ``gridswarm.bridge.messages``, ``keys``, ``session``, ``links`` (message schemas, key
   expressions, Zenoh set-up, the link emulator). No control, no physics.
3. roles: one class per process (``plant.role``, ``agents.role``, ``dso.role``, ``bridge.network``,
   ``bridge.recorder``, ``bridge.router``) on the skeleton ``bridge.role``.
4. application: ``gridswarm.app`` (CLI, launcher, in-process reference, replay, closed-loop
   analysis, benchmarks, the Python API, sweeps).

``import gridswarm as gs`` also gives the Python API of ``gridswarm.app.api`` (``gs.run``,
``gs.load_scenario``, ...; docs/api.md). This package is layer 0 and every process imports it,
so the API is loaded on first use of one of its names, never by ``import gridswarm`` itself.
"""

from typing import Any

__version__ = "0.2.0"

# "list_scenarios", not "scenarios": gridswarm.scenarios is the package of the shipped files, and a
# subpackage once imported is an attribute of this module that no __getattr__ would be asked for.
API = ("list_scenarios", "load_scenario", "run", "simulate", "powerflow", "dispatch", "sweep", "RunResult")


def __getattr__(name: str) -> Any:
    if name in API:
        from gridswarm.app import api

        return getattr(api, name)
    raise AttributeError(f"module 'gridswarm' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *API])
