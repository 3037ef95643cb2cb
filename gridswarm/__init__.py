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
   analysis, benchmarks).
"""

__version__ = "0.2.0"
