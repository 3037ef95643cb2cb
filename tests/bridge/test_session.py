"""A client session runs Zenoh's runtimes on one thread unless the user's ZENOH_RUNTIME says
otherwise, without leaving that choice to the processes it starts; a router keeps a receive pool
of its own (bridge/session.py)."""

import os
import subprocess
import sys

import pytest

from gridswarm.app.launcher import free_port

THREADS = """
import os
def threads():  # the names of this process's threads: Zenoh's pools are app-N, rx-N, tx-N, net-N
    return sorted(open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task"))
"""
CLIENT = (
    THREADS
    + """
import os, subprocess, sys, time
from gridswarm.bridge.session import open_session
with open_session(sys.argv[1]) as s:
    s.put("gs/probe", b"x")
    time.sleep(0.2)
    child = subprocess.run([sys.executable, "-c", "import os; print(os.environ.get('ZENOH_RUNTIME'))"],
                           capture_output=True, text=True).stdout.strip()
    print(child)
    print(*threads())
"""
)
ROUTER = (
    THREADS
    + """
import sys, time
from gridswarm.bridge.session import open_router, open_session
with open_router(sys.argv[1]), open_session(sys.argv[1]) as s:  # a link: the router's pools start
    s.put("gs/probe", b"x")
    time.sleep(0.2)
    print(*threads())
"""
)


def _run(code: str, *args: str, **env) -> list[str]:
    environ = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"} | env
    r = subprocess.run([sys.executable, "-c", code, *args], env=environ, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return r.stdout.splitlines()


def _pools(threads: str) -> set[str]:
    return {t.rsplit("-", 1)[0] for t in threads.split() if t != "python"}


@pytest.mark.slow
@pytest.mark.zenoh
def test_a_client_on_one_runtime_thread_unless_the_user_chose(endpoint):
    child, threads = _run(CLIENT, endpoint)
    assert child == "None" and not _pools(threads) - {"app"}, threads  # every task handed over to app
    mine = "(app: (worker_threads: 2))"
    child, threads = _run(CLIENT, endpoint, ZENOH_RUNTIME=mine)
    assert child == mine and _pools(threads) >= {"app", "rx", "tx", "net"}, threads


@pytest.mark.slow
def test_a_router_keeps_its_receive_pool():
    (threads,) = _run(ROUTER, f"tcp/127.0.0.1:{free_port()}")
    assert _pools(threads) == {"app", "rx"}, threads
