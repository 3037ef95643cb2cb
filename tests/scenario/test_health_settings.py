"""The [health] section loads with the scenario: its documented defaults, one rating for all or
one per converter, and errors with file and line."""

import pytest

from gridswarm.scenario import SCENARIO_DIR, HealthSettings, ScenarioError, load_scenario


def write(tmp_path, text, base="default.toml"):
    path = tmp_path / "s.toml"
    path.write_text(f'extends = "{SCENARIO_DIR / base}"\n{text}')
    return path


def test_without_a_section_the_defaults_apply():
    h = load_scenario("default").health
    assert h == HealthSettings()
    assert (h.freq_pu, h.v_pu, h.rating(6), h.dwell_s) == ((0.98, 1.02), (0.9, 1.1), 2.0, 1.0)


def test_the_chapter_4_converters_are_rated_15_kva(tmp_path):
    """Section 4.5: four 15 kVA converters, on the 10 kVA base of the Chapter 4 cases."""
    for name in ("ch4_two_dg_sync", "ch4_four_dg", "ch4_lab"):
        assert load_scenario(name).health.rating(0) == 1.5


def test_bands_and_one_rating_per_converter(tmp_path):
    sc = load_scenario(
        write(
            tmp_path,
            "[health]\nfreq_pu = [0.99, 1.01]\nv_limit_pu = [0.6, 1.4]\ns_rated_pu = [1, 1, 1, 1, 1, 1, 0.5]\n"
            "dwell_s = 0.5\nrefused_max = 0\n",
        )
    )
    h = sc.health
    assert (h.freq_pu, h.v_limit_pu, h.rating(0), h.rating(6), h.dwell_s, h.refused_max) == (
        (0.99, 1.01),
        (0.6, 1.4),
        1.0,
        0.5,
        0.5,
        0.0,
    )


@pytest.mark.parametrize(
    "text, words",
    [
        ("freq_pu = [1.01, 1.02]", ["freq_pu", "1 pu"]),
        ("v_pu = 1.1", ["v_pu", "[lo, hi]"]),
        ("v_limit_pu = [0.95, 1.5]", ["v_limit_pu", "enclose"]),
        ("s_rated_pu = [1.0, 2.0]", ["s_rated_pu", "2 entries", "expected 7"]),
        ("s_rated_pu = 0", ["s_rated_pu", "> 0"]),
        ("s_limit = 1.0", ["s_limit", "> 1"]),
        ("refused_max = 2", ["refused_max", "<= 1"]),
        ("dwell = 1.0", ["unknown key 'dwell'"]),
    ],
)
def test_bad_health_settings_name_file_and_line(tmp_path, text, words):
    path = write(tmp_path, f"[health]\n{text}\n")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert f"{path}:3" in msg and "[health]" in msg and all(w in msg for w in words), msg


def test_a_health_section_needs_grid_forming_converters(tmp_path):
    path = write(tmp_path, "[health]\ndwell_s = 2.0\n", base="appA_case1.toml")
    with pytest.raises(ScenarioError, match=r"s\.toml:2: .*health verdict judges grid-forming converters"):
        load_scenario(path)
