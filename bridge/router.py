"""The router role: the run's Zenoh router, a Python session in router mode (no zenohd binary is
needed), listening on one endpoint (loopback by default) until stopped."""

from __future__ import annotations

import zenoh

from gridswarm.bridge.role import Role
from gridswarm.bridge.session import open_router


class RouterRole(Role):
    role = "router"

    def open(self) -> zenoh.Session:
        return open_router(self.endpoint)

    def main(self) -> int:
        while not self.stop.wait(0.2):
            pass
        return 0
