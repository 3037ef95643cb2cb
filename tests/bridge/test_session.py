"""Every session of a gridswarm process runs Zenoh's runtimes on one thread, unless the user's
ZENOH_RUNTIME says otherwise (bridge/session.py)."""

import os
import subprocess
import sys

from gridswarm.app.launcher import free_port

PROBE = """
import os, sys
from gridswarm.bridge.session import open_router
with open_router(sys.argv[1]):
    print(os.environ["ZENOH_RUNTIME"], len(os.listdir("/proc/self/task")))
"""


def _probe(**env) -> tuple[str, int]:
    environ = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"} | env
    r = subprocess.run(
        [sys.executable, "-c", PROBE, f"tcp/127.0.0.1:{free_port()}"], env=environ, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    runtime, threads = r.stdout.rsplit(" ", 1)
    return runtime, int(threads)


def test_one_runtime_thread_unless_the_user_chose():
    runtime, threads = _probe()
    assert "handover: app" in runtime
    assert threads == 2  # Python's main thread and Zenoh's one worker
    mine = "(app: (worker_threads: 2))"
    runtime, threads = _probe(ZENOH_RUNTIME=mine)
    assert runtime == mine and threads > 2
