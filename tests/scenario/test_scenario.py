"""Scenario loader: every shipped scenario loads, the 69-bus data matches Tables C.1 and C.2, and
malformed files raise ScenarioError naming the line and key."""

import textwrap

import numpy as np
import pytest

from gridswarm.scenario import SCENARIO_DIR, ScenarioError, load_scenario, resolve_scenario

SHIPPED = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def test_all_scenarios_shipped():
    assert {
        "ieee69",
        "ch3_case1",
        "ch3_case2",
        "ch4_two_dg",
        "ch4_four_dg",
        "appA_case1",
        "appA_case2",
        "appA_case3",
    } <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_scenario_loads(name):
    sc = load_scenario(name)
    if sc.system is None:  # a study without a network (the offline dispatch benchmark)
        assert sc.dispatch is not None
    else:
        assert sc.system.net.n_bus >= 1 and sc.run.duration > 0 and sc.events
    assert sc.path == resolve_scenario(SCENARIO_DIR / f"{name}.toml")


def test_ieee69_data():
    sc = load_scenario("ieee69")
    s, b = sc.system, sc.system.bases
    assert (s.net.n_bus, s.net.n_branch, s.loads.n) == (69, 68, 48)
    assert s.loads.p.sum() * b.s_va / 1e3 == pytest.approx(3801.45, abs=1e-6)
    assert s.loads.q.sum() * b.s_va / 1e3 == pytest.approx(2693.20, abs=1e-6)
    assert s.net.br_r.sum() * b.z_ohm == pytest.approx(23.6252, abs=1e-9)  # the sum of Table C.2's resistances
    assert s.gfr.names == [f"DG{i}" for i in range(1, 8)]
    assert list(s.net.bus_ids[s.gfr.bus]) == [1, 11, 21, 31, 41, 51, 61]
    np.testing.assert_allclose(s.gfr.m_p, 9.5493e-4, rtol=1e-4)
    np.testing.assert_allclose(s.gfr.c_f, 1.10259, rtol=1e-5)
    np.testing.assert_allclose(s.gfr.n_q, 0.0238095, rtol=1e-5)
    assert np.all(s.loads.v_sizing == 1.0) and not s.loads.parallel.any()
    assert s.gfr.voltage_ff.all() and s.gfr.pf == ["share"] * 7
    (ev,) = sc.events
    assert (ev.t, ev.kind, ev.target, ev.params) == (0.5, "load_scale", "L61", {"factor": 1.2})
    assert (sc.run.duration, sc.run.step, sc.run.solver) == (2.0, 1e-4, "emt")


GOOD = """\
[bases]
s_va = 1e6
v_v = 1e3

[network]
units = "pu"
branches = [{ from = 1, to = 2, r_pu = 0.01, x_pu = 0.1 }]

[loads]
units = "pu"
table = [{ bus = 2, p_pu = 0.5, q_pu = 0.1 }]

[sg]
bus = 1
h = 3.5
d = 1.0
r_s = 0.01
l_s = 0.05

[run]
duration = 1.5

[[events]]
t = 0.1
kind = "load_scale"
target = "L2"
factor = 1.1
"""


def _write(tmp_path, text, name="case.toml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_good_minimal(tmp_path):
    sc = load_scenario(_write(tmp_path, GOOD))
    assert sc.name == "case" and sc.run.duration == 1.5 and sc.swarm is None
    assert sc.system.sg.names == ["SG1"] and sc.events[0].line == 23


@pytest.mark.parametrize(
    "old, new, line, words",
    [
        ("[run]", "[bogus]", 20, ["unknown section", "bogus"]),
        ("h = 3.5", "h = 3.5\nspeed = 2", 16, ["unknown key", "speed"]),
        ("h = 3.5\n", "", 13, ["missing required key", "'h'"]),
        ("d = 1.0", 'd = "one"', 16, ["'d'", "float"]),
        ("bus = 1\n", "bus = 7\n", 14, ["bus 7", "not in the network"]),
        ('kind = "load_scale"', 'kind = "explode"', 25, ["unknown event kind", "explode"]),
        ('target = "L2"', 'target = "L9"', 26, ["'L9'", "not an element"]),
        ("factor = 1.1", "factor = -1.0", 27, ["'factor'", "> 0"]),
        ("factor = 1.1", "factor = 0.0", 27, ["'factor'", "> 0", "load_set"]),  # the model refuses it mid-run
        ("factor = 1.1", "factor = nan", 27, ["'factor'", "finite"]),
        ("factor = 1.1", "gain = 1.1", 27, ["unknown key", "gain"]),
        ("l_s = 0.05", "l_s = 0.0", 18, ["'l_s'", "> 0"]),
        ("v_v = 1e3", "v_v = -1e3", 3, ["'v_v'", "> 0"]),
        ('units = "pu"\nbranches', 'units = "kv"\nbranches', 6, ["'units'", "ohm"]),
    ],
)
def test_malformed(tmp_path, old, new, line, words):
    assert old in GOOD
    p = _write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ScenarioError) as ei:
        load_scenario(p)
    msg = str(ei.value)
    assert f"{p}:{line}:" in msg, msg
    for w in words:
        assert w in msg, msg


@pytest.mark.parametrize(
    "points, words", [("[[0.0, 1.0], [10.0, 0.0]]", "every factor"), ("[[1.0, 1.0], [2.0, 1.0]]", "start at 0")]
)
def test_malformed_load_profile(tmp_path, points, words):
    text = GOOD.replace('kind = "load_scale"', 'kind = "load_profile"').replace(
        "factor = 1.1", f"every_s = 1.0\npoints = {points}"
    )
    with pytest.raises(ScenarioError, match=words):
        load_scenario(_write(tmp_path, text))


def test_load_profile_steps_fall_on_their_times(tmp_path):
    """Steps every 0.1 s, from t = 0.2 s for 3 s: the last at 3.2 s (not 3.2000000000000006)."""
    text = (
        GOOD.replace("t = 0.1", "t = 0.2")
        .replace('kind = "load_scale"', 'kind = "load_profile"')
        .replace("factor = 1.1", "every_s = 0.1\npoints = [[0.0, 1.0], [3.0, 0.4]]")
    )
    ev = load_scenario(_write(tmp_path, text)).events
    assert (
        len(ev) == 30
        and [e.t for e in ev[:3]] == [0.3, 0.4, 0.5]
        and ev[-1].t == 3.2
        and ev[-1].params["factor"] == pytest.approx(0.4)
    )


def test_bad_impedance_and_csv_rows(tmp_path):
    (tmp_path / "br.csv").write_text("from,to,r_ohm,x_ohm\n1,2,0.1,0.2\n2,3,-0.1,0.2\n")
    text = GOOD.replace(
        'units = "pu"\nbranches = [{ from = 1, to = 2, r_pu = 0.01, x_pu = 0.1 }]', 'units = "ohm"\nbranches = "br.csv"'
    )
    with pytest.raises(ScenarioError, match=r"br\.csv:3: negative impedance"):
        load_scenario(_write(tmp_path, text))
    (tmp_path / "br.csv").write_text("from,to,r_ohm,x_ohm\n1,2,0.1,0.2\n2,3,0.1\n")
    with pytest.raises(ScenarioError, match=r"br\.csv:3: missing column 'x_ohm'"):
        load_scenario(_write(tmp_path, text))
    (tmp_path / "br.csv").write_text("from,to,r_ohm,x_ohm\n1,2,0,0\n")
    with pytest.raises(ScenarioError, match=r"br\.csv:2: zero series impedance"):
        load_scenario(_write(tmp_path, text))


def test_list_length_and_toml_syntax(tmp_path):
    p = _write(tmp_path, GOOD.replace("h = 3.5", "h = [3.5, 4.0]"))
    with pytest.raises(ScenarioError, match=r":15: \[sg\] key 'h' has 2 entries, expected 1"):
        load_scenario(p)
    p = _write(tmp_path, GOOD.replace("h = 3.5", "h = = 3.5"))
    with pytest.raises(ScenarioError, match="invalid TOML.*line 15"):
        load_scenario(p)


def test_resolve_unknown_name():
    with pytest.raises(ScenarioError, match="no such scenario"):
        resolve_scenario("no_such_case")


def test_gfr_level_per_converter(tmp_path):
    """``level`` is one for all converters or one per converter; a wrong one names the key and line."""
    from gridswarm.plant.model import Model

    base = Model(load_scenario(resolve_scenario("ch4_four_dg")).system)
    p = _write(
        tmp_path,
        f"""\
        extends = "{SCENARIO_DIR / "ch4_four_dg.toml"}"
        [gfr]
        level = ["full", "ideal", "static_cc", "full"]
        """,
    )
    sys_ = load_scenario(p).system
    assert list(sys_.gfr.levels) == ["full", "ideal", "static_cc", "full"]
    assert Model(sys_).n == base.n - 8 - 4
    bad = _write(tmp_path, p.read_text().replace('"static_cc"', '"fast"'), "bad.toml")
    with pytest.raises(ScenarioError, match=r"bad\.toml:3:.*'level' = 'fast' is not one of"):
        load_scenario(bad)
