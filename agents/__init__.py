"""Agents: the control laws (layer 1: consensus secondary, triggers, graphs, dispatch, incremental
secondary, synchronisation) and the agent role (``agents.role``, layer 3).

The laws import only numpy/scipy, gridswarm.plant data types and gridswarm.agents itself: no
Zenoh, no message type, no process. ``agents.role`` may import the wire and the role skeleton."""
