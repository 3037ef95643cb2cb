"""The plant: network data and per unit, vectorised device blocks, power flow, initialisation,
integrators, linear analysis (layer 1, models and laws), and the plant role (``plant.role``,
layer 3).

Layer 1 here imports only numpy, scipy, numba and gridswarm.plant itself (and gridswarm.errors):
no Zenoh, no message type, no process, nothing from agents, dso, bridge or app. ``plant.role``
may import the wire (gridswarm.bridge messages, keys, session) and the role skeleton
(gridswarm.bridge.role)."""
