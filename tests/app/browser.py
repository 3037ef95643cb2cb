"""Headless Chromium driven over the DevTools protocol, for the tests that look at the web viewer
the way a person does: open a page on loopback, take screenshots."""

import base64
import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

CHROMIUMS = ("chromium", "chromium-browser", "google-chrome")


def find_chromium() -> str | None:
    return next((path for name in CHROMIUMS if (path := shutil.which(name))), None)


class Browser:
    """One headless Chromium (its own process group and profile under ``profile``) with one page.
    WebGL runs on SwiftShader, the CPU renderer, so no GPU or display is needed."""

    def __init__(self, binary: str, profile: Path, width: int = 1600, height: int = 1000):
        import websocket

        profile.mkdir(parents=True, exist_ok=True)
        self.proc = subprocess.Popen(
            [
                binary,
                "--headless=new",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",  # Chromium picks a free one and writes it to DevToolsActivePort
                f"--user-data-dir={profile}",
                "--no-sandbox",  # CI runs as root
                "--no-first-run",
                "--no-default-browser-check",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                f"--window-size={width},{height}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            port = self._port(profile / "DevToolsActivePort")
            page = self._page(port)
            self.ws = websocket.create_connection(page, timeout=60, suppress_origin=True)
            self.n, self.events = 0, []
            self.call(
                "Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False
            )
        except BaseException:
            self.close()
            raise

    def _port(self, active: Path, timeout: float = 30.0) -> int:
        end = time.monotonic() + timeout
        while not (active.exists() and active.read_text().strip()):
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"chromium did not open its DevTools port (exit status {self.proc.poll()})")
            time.sleep(0.1)
        return int(active.read_text().split()[0])

    def _page(self, port: int) -> str:
        import urllib.request

        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=10) as r:
            targets = json.load(r)
        return next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")

    def call(self, method: str, **params) -> dict:
        """One DevTools command; its result (the events that come first are kept)."""
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv())
            if reply.get("id") == self.n:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]
            if "method" in reply:
                self.events.append(reply["method"])

    def open(self, url: str) -> None:
        """Load ``url`` and wait for its load event (the page's scripts then keep running)."""
        self.events = []
        self.call("Page.enable")
        self.call("Page.navigate", url=url)
        while "Page.loadEventFired" not in self.events:
            self.events.append(json.loads(self.ws.recv()).get("method"))

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        if getattr(self, "ws", None) is not None:
            self.ws.close()
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(timeout=10)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
