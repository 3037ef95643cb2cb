"""The Python API (gridswarm/app/api.py): ``import gridswarm as gs`` stays light and reaches it on
first use; its functions return what the verbs' --json print; a run's measurements as a frame."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import gridswarm as gs
from gridswarm.app import api
from gridswarm.app.cli import main
from gridswarm.app.reference import run_reference
from gridswarm.errors import InputError
from gridswarm.scenario import ScenarioError

DOC = Path(__file__).resolve().parents[2] / "docs" / "api.md"


def test_import_gridswarm_loads_no_application():
    """Every process imports gridswarm: the package alone imports no layer above it, no NumPy, no
    Zenoh; ``gs.run`` and the other names of the API load it on first use."""
    tops = "('gridswarm', 'numpy', 'zenoh')"
    code = f"import sys, gridswarm\nprint(sorted(m for m in sys.modules if m.split('.')[0] in {tops}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['gridswarm']"
    assert (gs.run, gs.load_scenario, gs.sweep, gs.RunResult) == (api.run, api.load_scenario, api.sweep, api.RunResult)
    import gridswarm.scenario  # noqa: F401 - and with it the subpackages gridswarm.scenarios, gridswarm.plant, ...

    assert all(getattr(gs, name) is getattr(api, name) for name in gs.API)  # none hidden by a subpackage
    assert "default" in {s["name"] for s in gs.list_scenarios()}
    assert "run" in dir(gs)
    with pytest.raises(AttributeError):
        gs.no_such_name  # noqa: B018


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.split() == ["gridswarm", gs.__version__]


def test_a_reference_run_and_its_measurements(tmp_path):
    """``gs.run(..., mode="reference")``: the summary of ``gridswarm run --reference``, and every
    period's measurements of every converter, long format, units in the column names."""
    sc = gs.load_scenario("ch4_two_dg", {"links.delay_s": 0.02})
    res = gs.run(sc, mode="reference", duration=0.05, out=tmp_path / "run")
    assert res.ok and res.mcap is None and res.summary["sim_s"] == 0.05
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == res.summary
    assert gs.load_scenario(tmp_path / "run" / "scenario.toml").to_toml() == sc.to_toml()
    df = res.measurements()
    assert list(df.columns) == ["t_s", "dg", *api.MEASURED.values()]
    ref = run_reference(sc, 0.05)
    assert len(df) == 2 * len(ref.meas) == 10 and list(df["dg"][:2]) == ["DG1", "DG2"]
    np.testing.assert_array_equal(df["t_s"], [m.t for period in ref.meas for m in period])
    np.testing.assert_array_equal(df["freq_pu"], [m.freq for period in ref.meas for m in period])
    np.testing.assert_array_equal(df["p_f_pu"], [m.p_f for period in ref.meas for m in period])


def test_powerflow_and_simulate_return_what_json_prints(capsys):
    assert main(["powerflow", "default", "--json", "--set", "loads.sizing=nominal"]) == 0
    assert json.loads(capsys.readouterr().out) == gs.powerflow("default")
    assert main(["simulate", "ch4_two_dg", "--duration", "0.01", "--json"]) == 0
    printed, mine = json.loads(capsys.readouterr().out), gs.simulate("ch4_two_dg", duration=0.01)
    assert printed.keys() == mine.keys() and printed["final"] == mine["final"] and printed["states"] == mine["states"]


def test_api_errors_are_the_cli_errors():
    with pytest.raises(ScenarioError, match=r"^--set links.delay_s=-1: \[links\]"):
        gs.run(gs.load_scenario("default", {"links.delay_s": -1}), mode="reference")
    with pytest.raises(InputError, match="mode must be one of"):
        gs.run("default", mode="fast")


@pytest.mark.slow
@pytest.mark.zenoh
def test_the_worked_example_of_docs_api_runs(tmp_path, monkeypatch):
    """Every ``python`` block of docs/api.md, in order, in one namespace, in a folder of its own
    (a traceback names the doc's line)."""
    text = DOC.read_text()
    blocks = [
        (text.count("\n", 0, m.start(1)), m.group(1)) for m in re.finditer(r"^```python\n(.*?)^```$", text, re.M | re.S)
    ]
    assert len(blocks) == 5
    monkeypatch.chdir(tmp_path)
    ns = {"__name__": "docs_api"}
    for line, code in blocks:
        exec(compile("\n" * line + code, str(DOC), "exec"), ns)
    assert ns["sc"].swarm.links.default.delay_s == 0.05 and "default" in ns["names"]
    assert ns["res"].ok and list(ns["nadir"].index) == [f"DG{i}" for i in range(1, 8)] and (ns["nadir"] < 1).all()
    assert ns["lock"].ok and ns["lock"].mcap == Path("runs/two_dg/run.mcap") and ns["lock"].mcap.exists()
    assert ns["flow"]["converged"] and ns["ed"]["centralised"]["feasible"]
    assert [r["status"] for r in ns["sw"].rows] == ["done", "done"]
