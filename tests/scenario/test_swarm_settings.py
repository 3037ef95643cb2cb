"""The swarm settings load with the scenario: [secondary], [links] (with [[links.event]] in every
documented form) and [plant], errors with file and line."""

import pytest

from gridswarm.scenario import SCENARIO_DIR, LinkChange, ScenarioError, load_scenario


def write(tmp_path, text):
    path = tmp_path / "s.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / "default.toml"}"\n{text}')
    return path


def test_defaults_of_the_default_case():
    sw = load_scenario("default").swarm
    assert sw.agents == tuple(f"DG{i}" for i in range(1, 8))
    assert sw.graph.in_neighbours("DG3") == {"DG2": 1.0} and sw.graph.pinning == {"DG1": 1.0}
    assert (sw.secondary.c_f, sw.links.default.delay_s, sw.plant.period_s, sw.plant.mode) == (
        1.0,
        0.01,
        0.01,
        "lockstep",
    )


@pytest.mark.parametrize(
    "edges, pairs",
    [
        ('"DG3->DG4"', (("DG3", "DG4"),)),
        ('"DG2-DG3"', (("DG2", "DG3"), ("DG3", "DG2"))),
        ('"2-3, 1->2"', (("DG2", "DG3"), ("DG3", "DG2"), ("DG1", "DG2"))),
        ('["DG3->DG4", "5-6"]', (("DG3", "DG4"), ("DG5", "DG6"), ("DG6", "DG5"))),
        ("[]", ()),
    ],
)
def test_link_events_take_the_documented_edge_forms(tmp_path, edges, pairs):
    sc = load_scenario(write(tmp_path, f'[[links.event]]\nt = 1.5\nop = "cut"\nedges = {edges}\n'))
    assert sc.swarm.links.events == (LinkChange(1.5, "cut", pairs),)


@pytest.mark.parametrize(
    "text, line, words",
    [
        ('[[links.event]]\nt = 1\nop = "cut"\nedges = "DG3->DG9"\n', 5, ["edges", "'DG9' is not a converter"]),
        ('[[links.event]]\nt = 1\nop = "cut"\nedges = "DG3"\n', 5, ["edges", "must be 'A->B'"]),
        ('[[links.event]]\nt = 1\nop = "set"\n', 2, ["needs at least one of delay_s"]),
        ('[[links.event]]\nt = -1\nop = "cut"\n', 2, ["t >= 0"]),
        ('[[links.event]]\nt = 1\nop = "set"\nloss = 1.5\n', 2, ["out of range"]),
        ("[plant]\nperiod_s = 0.0\n", 3, ["period_s must be > 0"]),
        ('[plant]\nmode = "fast"\n', 3, ["mode must be"]),
        ("[secondary]\nc_f = true\n", 3, ["'c_f' must be float"]),
        ('[secondary]\nleader = "DG9"\n', 3, ["leader 'DG9'"]),
    ],
)
def test_bad_swarm_settings_name_file_and_line(tmp_path, text, line, words):
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}:{line}:") and all(w in msg for w in words), msg


def test_swarm_sections_need_grid_forming_converters(tmp_path):
    path = tmp_path / "sg.toml"
    path.write_text('extends = "{}"\n[secondary]\nc_f = 2.0\n'.format(SCENARIO_DIR / "appA_case3.toml"))
    with pytest.raises(ScenarioError, match="needs grid-forming converters"):
        load_scenario(path)
