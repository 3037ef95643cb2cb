"""Agents: control laws (consensus secondary, dispatch, triggers, sync, black start) and the agent process."""
