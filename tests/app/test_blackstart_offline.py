"""``gridswarm blackstart``: the protocol on the offline harness, as a user runs it. The literal
protocol's orphan race of the t = 0 energisation is found over seeded orderings; the hardened one
is free of it; bad input gets one line and exit status 2."""

import json

from gridswarm.app.cli import main


def run_json(capsys, *args) -> dict:
    assert main(["blackstart", "blackstart_ieee69", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_one_run_restores_the_case_study_in_order(capsys):
    r = run_json(capsys)
    assert r["protocol"] == "hardened" and r["orphans"] == []
    assert r["connection_order"] == [f"DG{k}" for k in range(1, 8)]
    assert r["used_graph"] == [[f"DG{k}", f"DG{k + 1}"] for k in range(1, 7)]
    assert list(r["switch_times_s"]) == ["10-11", "20-21", "30-31", "40-41", "8-51", "60-61"]


def test_the_literal_race_is_found_and_the_hardened_protocol_is_free_of_it(capsys):
    literal = run_json(capsys, "--orderings", "20", "--protocol", "literal")
    assert literal["energised_together"] == ["DG2", "DG3"]
    assert 3 <= literal["with_orphans"] < 20  # found, and not in every ordering
    assert all(set(r["orphans"]) <= {"DG2", "DG3"} for r in literal["runs"])
    hardened = run_json(capsys, "--orderings", "20")
    assert hardened["with_orphans"] == 0


def test_bad_input_is_one_line(capsys):
    assert main(["blackstart", "blackstart_ieee69", "--orderings", "0"]) == 2
    assert "--orderings must be >= 1" in capsys.readouterr().err
    assert main(["blackstart", "default"]) == 2
    assert "no [blackstart] section" in capsys.readouterr().err
