"""Session-wide test set-up: keep Rerun, the launcher's run state files (and other XDG users) out
of the real home directory; a real Zenoh router process for the tests that need one; the shared
69-bus case. The package is installed (editable), so no sys.path changes."""

import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager

import pytest

from gridswarm.app.launcher import free_port
from gridswarm.plant.model import Model
from gridswarm.scenario import load_scenario


@contextmanager
def zenoh_router(proto: str = "tcp", config=None, run: str = "test"):
    """A real Zenoh router process (``gridswarm router``, with the configuration file ``config``
    if given) on a free loopback port; yields its endpoint."""
    port = free_port()
    ep = f"{proto}/127.0.0.1:{port}"
    env = dict(os.environ, **({"GS_ZENOH_CONFIG": str(config)} if config else {}))
    cmd = [sys.executable, "-m", "gridswarm", "router", "--run", run, "--endpoint", ep]
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL, env=env)
    try:
        end = time.monotonic() + 30  # a busy machine takes its time to start a Python process
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), 0.2).close()
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < end, "the Zenoh router did not come up"
                time.sleep(0.05)
        yield ep
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.fixture(scope="module")
def endpoint():
    with zenoh_router() as ep:
        yield ep


@pytest.fixture
def router():
    with zenoh_router() as ep:
        yield ep


@pytest.fixture(scope="session")
def ieee69():
    return load_scenario("ieee69")


@pytest.fixture(scope="session")
def ieee69_model(ieee69):
    return Model(ieee69.system)


@pytest.fixture(scope="session", autouse=True)
def _xdg_tmp(tmp_path_factory):
    base = tmp_path_factory.mktemp("xdg")
    old = {k: os.environ.get(k) for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME", "XDG_STATE_HOME")}
    for k in old:
        os.environ[k] = str(base / k.lower())
    yield
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
