"""The progress helper off a terminal: plain lines at their interval with done/total, elapsed and
ETA; nothing for a short job; on only where asked (the command line's switch or ``show``)."""

import io
import time

from gridswarm.app import progress
from gridswarm.app.progress import Progress


class Clock:
    """time.monotonic for the helper, moved by hand."""

    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_plain_lines_every_interval_with_elapsed_and_eta(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(time, "monotonic", clock)
    out = io.StringIO()
    with Progress("run default", 10.0, "sim s", decimals=2, show=True, file=out, every_s=5.0) as bar:
        for k in range(1, 11):
            clock.t += 1.0
            bar.set(k * 1.0, f"links {600 + k} msg/sim s")
    lines = out.getvalue().splitlines()
    assert lines == [
        "run default: 5.00/10.00 sim s (50 %), 00:05 elapsed, ETA 00:05, links 605 msg/sim s",
        "run default: 10.00/10.00 sim s (100 %), 00:10 elapsed, ETA 00:00, links 610 msg/sim s",
        "run default: done, 00:10 elapsed",
    ]


def test_a_short_job_prints_nothing_and_a_failed_one_is_not_done(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(time, "monotonic", clock)
    out = io.StringIO()
    with Progress("orphan race", 3, "orderings", show=True, file=out, every_s=5.0) as bar:
        for _ in range(3):
            clock.t += 1.0
            bar.advance()
    assert out.getvalue() == ""
    try:
        with Progress("delay sweep", 4, "delays", show=True, file=out, every_s=5.0) as bar:
            clock.t += 6.0
            bar.advance(note="T = 1 ms")
            raise RuntimeError("no convergence")
    except RuntimeError:
        pass
    assert out.getvalue() == "delay sweep: 1/4 delays (25 %), 00:06 elapsed, ETA 00:18, T = 1 ms\n"


def test_an_open_count_has_no_eta(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(time, "monotonic", clock)
    out = io.StringIO()
    with Progress("replay: writing run.rrd", None, "series", show=True, file=out, every_s=1.0) as bar:
        clock.t += 2.0
        bar.advance(3)
    assert out.getvalue().splitlines()[0] == "replay: writing run.rrd: 3 series, 00:02 elapsed"


def test_shown_only_where_asked(monkeypatch):
    clock = Clock()
    monkeypatch.setattr(time, "monotonic", clock)
    monkeypatch.setenv(progress.EVERY_ENV, "0.5")
    for enabled, show, shown in ((False, None, False), (True, None, True), (True, False, False), (False, True, True)):
        monkeypatch.setattr(progress, "_enabled", enabled)
        out = io.StringIO()
        with Progress("dispatch", 2, "runs", show=show, file=out) as bar:
            clock.t += 1.0
            bar.advance()
        assert bool(out.getvalue()) == shown, (enabled, show)
