"""LinkEmulator: delay, jitter, loss, cuts and reproducibility, in sim time (no middleware)."""

import pytest

from gridswarm.bridge.links import LinkEmulator
from gridswarm.scenario import LinkParams, Links

EDGES = [("DG1", "DG2", 1.0), ("DG2", "DG3", 1.0), ("DG2", "DG1", 1.0)]


def emu(seed=0, **kw):
    return LinkEmulator(Links(LinkParams(**kw)), EDGES, seed)


def test_delay_is_exact_in_sim_time():
    e = emu(delay_s=0.01)
    e.send("DG1", 0.02, "m")
    assert e.due(0.0299) == []
    (d,) = e.due(0.03)  # 0.02 + 0.01 with round-off absorbed
    assert (d.src, d.dst, d.t_sent, d.msg) == ("DG1", "DG2", 0.02, "m")
    assert d.t_due == pytest.approx(0.03, abs=1e-15)
    assert e.due(1.0) == []


def test_out_edges_and_counters():
    e = emu(delay_s=0.0)
    e.send("DG2", 0.0, "x")
    assert [(d.src, d.dst) for d in e.due(0.0)] == [("DG2", "DG3"), ("DG2", "DG1")]  # edge order
    st = {(s.src, s.dst): s for s in e.state()}
    assert st["DG2", "DG3"].sent == st["DG2", "DG3"].delivered == 1 and st["DG1", "DG2"].sent == 0


def test_loss_rate():
    e = emu(loss=0.2)
    for k in range(5000):
        e.send("DG1", k * 0.01, k)
    got = len(e.due(1e9))
    (s,) = [s for s in e.state() if s.src == "DG1"]
    assert s.sent == 5000 and s.dropped + s.delivered == 5000 and s.delivered == got
    assert abs(s.dropped / 5000 - 0.2) < 0.03


def test_cut_link_delivers_nothing():
    e = emu()
    e.cut([["DG1", "DG2"]])
    for k in range(10):
        e.send("DG1", k * 0.01, k)
    assert e.due(1e9) == []
    assert [(s.cut, s.sent, s.dropped) for s in e.state() if s.src == "DG1"] == [(True, 10, 10)]


def drops(seed):
    e = emu(seed, loss=0.3, jitter_s=0.005)
    for k in range(300):
        e.send("DG1", k * 0.01, k)
        e.send("DG2", k * 0.01, k)
    return [(d.src, d.dst, d.msg, d.t_due) for d in e.due(1e9)]


def test_same_seed_same_result_other_seed_differs():
    assert drops(1) == drops(1)
    assert drops(1) != drops(2)


def test_link_fate_independent_of_other_links():
    a, b = emu(7, loss=0.5), emu(7, loss=0.5)
    for k in range(200):
        a.send("DG1", k, k)
        b.send("DG1", k, k)
        b.send("DG2", k, k)  # extra traffic on other links must not change DG1->DG2
    only = lambda e: [d.msg for d in e.due(1e9) if d.src == "DG1"]
    assert only(a) == only(b)


def test_jitter_within_bounds():
    e = emu(delay_s=0.01, jitter_s=0.004)
    for k in range(2000):
        e.send("DG1", 1.0, k)
    lat = [d.t_due - d.t_sent for d in e.due(1e9)]
    assert len(lat) == 2000 and min(lat) >= 0.01 - 1e-12 and max(lat) <= 0.014 + 1e-12
    assert max(lat) - min(lat) > 0.003  # really jittered


def test_changes_apply_to_later_messages():
    e = emu(delay_s=0.01)
    e.send("DG1", 0.0, "old")
    e.set([["DG1", "DG2"]], delay_s=0.05)
    e.send("DG1", 0.0, "new")
    assert [d.msg for d in e.due(0.01)] == ["old"]
    assert [d.msg for d in e.due(0.05)] == ["new"]
    e.cut([["DG1", "DG2"]])
    e.send("DG1", 1.0, "cut")
    e.restore([["DG1", "DG2"]])
    e.send("DG1", 1.0, "back")
    assert [d.msg for d in e.due(2.0)] == ["back"]
    e.set([], loss=1.0)  # empty = all links
    assert all(s.loss == 1.0 for s in e.state())


def test_bad_changes_raise():
    e = emu()
    with pytest.raises(ValueError, match="DG3->DG1 is not a link"):
        e.cut([["DG3", "DG1"]])
    with pytest.raises(ValueError, match="loss"):
        e.set([], loss=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        e.set([], delay_s=-1)
