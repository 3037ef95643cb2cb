"""Reuse of a scenario: ``extends`` by shipped name, overrides (``--set``) validated like the file
and named in every error, and the resolved scenario as one TOML text that loads back to the same
scenario (what a run records)."""

import dataclasses
import json

import numpy as np
import pytest

from gridswarm.app.cli import main
from gridswarm.scenario import SCENARIO_DIR, Scenario, ScenarioError, load_scenario, load_scenario_text
from gridswarm.scenario.source import parse_value

SHIPPED = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def same(a, b, where="") -> None:  # noqa: C901
    """Equal, field by field, arrays element by element (bit for bit); file positions (an event's
    line, for its errors) aside."""
    if isinstance(a, Scenario):
        for f in dataclasses.fields(a):
            if f.name not in ("path", "raw", "source"):
                same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif dataclasses.is_dataclass(a):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            if f.name != "line":
                same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and np.isnan(a):
        assert np.isnan(b), where
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def test_extends_a_shipped_scenario_by_name(tmp_path):
    mine = tmp_path / "mine.toml"
    mine.write_text('extends = "default"\n[links]\ndelay_s = 0.03\n')
    sc = load_scenario(mine)
    assert sc.name == "mine" and sc.swarm.links.default.delay_s == 0.03
    assert len(sc.swarm.agents) == 7 and sc.system.net.n_bus == 69  # the 69-bus CSVs, relative to the base
    (tmp_path / "other.toml").write_text('extends = "no_such_base"\n')
    with pytest.raises(ScenarioError, match="other.toml:1: extends: 'no_such_base' is neither"):
        load_scenario(tmp_path / "other.toml")


@pytest.mark.parametrize(
    "text, value",
    [
        ("0.05", 0.05),
        ("3", 3),
        ('"ring"', "ring"),
        ("ring", "ring"),  # a bare word is a string
        ("[1e-7, 2e-7]", [1e-7, 2e-7]),
        ("true", True),
        ("50ms", "50ms"),  # not a TOML value: the loader says what it wants
        ("1\nw = 2", "1\nw = 2"),  # one value, never more keys
    ],
)
def test_set_values_are_toml(text, value):
    assert parse_value(text) == value


def test_overrides_change_the_scenario_and_only_it():
    base = load_scenario("default")
    sc = load_scenario(
        "default",
        {"links.delay_s": 0.05, "secondary.graph": "ring", "gfr.m_p": [2e-7] * 7, "events.0.t": 1.0, "run.duration": 3},
    )
    assert sc.swarm.links.default.delay_s == 0.05 and sc.run.duration == 3.0 and sc.events[0].t == 1.0
    edges = {(src, dst) for src, dst, _ in sc.swarm.graph.edges}
    assert ("DG7", "DG1") in edges and ("DG7", "DG1") not in {(s, d) for s, d, _ in base.swarm.graph.edges}
    np.testing.assert_allclose(sc.system.gfr.m_p, 2 * base.system.gfr.m_p)
    derived = load_scenario(base, {"links.delay_s": 0.02})  # from a loaded scenario: the base is untouched
    assert derived.swarm.links.default.delay_s == 0.02 and base.swarm.links.default.delay_s == 0.01
    assert load_scenario(sc, {"links.jitter_s": 0.001}).swarm.links.default.delay_s == 0.05  # earlier ones kept


@pytest.mark.parametrize(
    "overrides, start",
    [
        ({"links.delay_s": -1}, "--set links.delay_s=-1: [links]"),
        ({"links.dleay_s": 0.1}, "--set links.dleay_s=0.1: [links] unknown key 'dleay_s'"),
        ({"gfr.m_p": "abc"}, '--set gfr.m_p="abc": [gfr]'),
        ({"plant.period_s": 0}, "--set plant.period_s=0: [plant]"),
        ({"secondary.graph": "star"}, '--set secondary.graph="star": [secondary]'),
        ({"nosuch.key": 1}, "--set nosuch.key=1: [nosuch] unknown section"),
        ({"events.5.t": 1.0}, "--set events.5.t=1.0: events.5 is not an element of the array (1 elements)"),
        ({"run.duration.x": 1}, "--set run.duration.x=1: run.duration is a value, not a table"),
        ({"extends": "ieee69"}, "--set extends: 'extends' is resolved before"),
        ({"links..x": 1}, "--set links..x: want SECTION.KEY=VALUE"),
    ],
)
def test_a_bad_override_is_named(overrides, start):
    with pytest.raises(ScenarioError) as exc:
        load_scenario("default", overrides)
    assert str(exc.value).startswith(start), str(exc.value)


@pytest.mark.parametrize("verb", ["powerflow", "run", "simulate", "analyze", "plant"])
def test_every_scenario_verb_takes_set(capsys, verb):
    argv = [verb, "default", "--set", "links.delay_s=0.01", "--set", "links.dleay_s=1"]
    assert main(argv + (["--run", "x"] if verb == "plant" else [])) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()  # one line, naming the override
    assert err.startswith(f"gridswarm {verb}: error: --set links.dleay_s=1: [links] unknown key 'dleay_s'")


def test_scenarios_lists_the_shipped_ones(capsys):
    assert main(["scenarios", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == SHIPPED
    by = {r["name"]: r for r in rows}
    assert by["default"]["extends"] == "ieee69" and "69-bus" in by["default"]["description"]
    assert by["fig2_22_gain_7p5"]["description"] == by["default"]["description"]  # inherited through extends
    assert all(r["description"] for r in rows)


@pytest.mark.parametrize("name", SHIPPED)
def test_the_resolved_scenario_loads_back_the_same(tmp_path, name):
    sc = load_scenario(name, {"run.duration": 1.5})
    text = sc.to_toml()
    back = load_scenario_text(text, tmp_path / "elsewhere" / "scenario.toml")  # no CSV next to it
    same(sc, back)
    assert back.to_toml() == text


def test_a_csv_path_in_an_override_is_from_the_working_directory(tmp_path, monkeypatch):
    (tmp_path / "loads.csv").write_text((SCENARIO_DIR / "data/ieee69/loads.csv").read_text())
    monkeypatch.chdir(tmp_path)
    sc = load_scenario("ieee69", {"loads.table": "loads.csv"})
    same(sc.system.loads, load_scenario("ieee69").system.loads)
