"""Zenoh key expressions of a run, all under ``gs/<run>/`` (DESIGN.md "Messages and keys").

``CHANNELS`` maps each key pattern to its message type: the recorder names MCAP channels and
schemas from it, and every subscriber decodes with the type of its key.
"""

from __future__ import annotations

from gridswarm.bridge import messages as M


class Keys:
    def __init__(self, run: str):
        if not run or any(c in run for c in "/*$#?"):
            raise ValueError(f"run name {run!r} must be non-empty and contain none of / * $ # ?")
        self.run = run
        self.root = f"gs/{run}"

    def meas(self, dg: str) -> str:
        return f"{self.root}/plant/meas/{dg}"

    def cmd(self, dg: str) -> str:
        return f"{self.root}/plant/cmd/{dg}"

    def agent_out(self, dg: str) -> str:
        return f"{self.root}/agent/{dg}/out"

    def dispatch_status(self, dg: str) -> str:
        return f"{self.root}/agent/{dg}/dispatch"

    def sync_status(self, dg: str) -> str:
        return f"{self.root}/agent/{dg}/sync"

    def blackstart_status(self, dg: str) -> str:
        return f"{self.root}/agent/{dg}/blackstart"

    @property
    def dso_out(self) -> str:
        return f"{self.root}/dso/out"

    @property
    def dso_status(self) -> str:
        return f"{self.root}/dso/status"

    def link(self, src: str, dst: str) -> str:
        return f"{self.root}/link/{src}/{dst}"

    def tick(self, dst: str) -> str:
        return f"{self.root}/bridge/tick/{dst}"

    def alive(self, role: str, ident: str) -> str:
        return f"{self.root}/alive/{role}/{ident}"

    @property
    def clock(self) -> str:
        return f"{self.root}/plant/clock"

    @property
    def profile(self) -> str:
        return f"{self.root}/plant/profile"

    @property
    def breaker(self) -> str:
        return f"{self.root}/plant/breaker"

    @property
    def link_stats(self) -> str:
        return f"{self.root}/bridge/stats"

    @property
    def link_table(self) -> str:
        return f"{self.root}/bridge/links"

    @property
    def admin_links(self) -> str:
        return f"{self.root}/admin/links"

    def events(self, role: str, ident: str) -> str:
        """Where one process publishes its events: only that process may write it."""
        return f"{self.root}/events/{role}/{ident}"

    @property
    def all_events(self) -> str:
        return f"{self.root}/events/**"

    @property
    def control(self) -> str:
        return f"{self.root}/control"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/**"

    def message_type(self, key: str) -> type | None:
        """The message type published on ``key`` (None for keys outside the run)."""
        if not key.startswith(self.root + "/"):
            return None
        parts = key[len(self.root) + 1 :].split("/")
        return CHANNELS.get(_pattern(parts))


def _pattern(parts: list[str]) -> str:
    if parts[:2] == ["plant", "meas"] or parts[:2] == ["plant", "cmd"] or parts[:2] == ["bridge", "tick"]:
        return "/".join(parts[:2]) + "/*"
    if parts[0] == "agent" and len(parts) == 3:
        return f"agent/*/{parts[2]}"
    if parts[0] in ("link", "events") and len(parts) == 3:
        return f"{parts[0]}/*/*"
    return "/".join(parts)


CHANNELS: dict[str, type] = {
    "plant/meas/*": M.Meas,
    "plant/cmd/*": M.SetPoint,
    "plant/clock": M.Clock,
    "plant/profile": M.Profile,
    "agent/*/out": M.AgentOut,
    "agent/*/dispatch": M.DispatchStatus,
    "agent/*/sync": M.SyncStatus,
    "agent/*/blackstart": M.BlackStartStatus,
    "dso/out": M.AgentOut,
    "dso/status": M.DsoStatus,
    "link/*/*": M.Delivery,
    "bridge/tick/*": M.Tick,
    "bridge/stats": M.LinkStats,
    "bridge/links": M.LinkTable,
    "events/*/*": M.Event,
    "control": M.Control,
}
