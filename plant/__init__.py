"""Plant: network data, per-unit, device models, power flow, integrator and the plant process."""
