"""``gridswarm simulate`` as a user runs it: any shipped case, its summary, NPZ and plot."""

import json

import numpy as np
import pytest

from gridswarm.app.cli import main


@pytest.mark.slow
@pytest.mark.parametrize("case, devices", [("ch3_case1", ["DG1", "DG2"]), ("appA_case3_exact", ["SG1", "INV1"])])
def test_simulate_summary_npz_and_plot(tmp_path, capsys, case, devices):
    """Grid-forming converters and the Appendix A machine and interlinking converter alike: the
    summary names every AC source, the NPZ holds every device's outputs, the PNG is written."""
    npz, png = tmp_path / "run.npz", tmp_path / "run.png"
    assert main(["simulate", case, "--duration", "0.3", "--out", str(npz), "--plot", str(png), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert list(rep["final"]["freq_pu"]) == devices
    assert all(abs(f - 1.0) < 0.01 for f in rep["final"]["freq_pu"].values())
    assert rep["files"] == [str(npz), str(png)] and png.stat().st_size > 10_000
    data = np.load(npz)
    assert data["t"][-1] == pytest.approx(0.3)
    key = "freq" if case.startswith("ch3") else "sg.freq"
    assert data[key].shape[0] == data["t"].size and np.all(np.isfinite(data[key]))
    if case.startswith("appA"):
        assert rep["solver"] == "adaptive" and len(rep["final"]["dc_v_pu"]) == 2 and "dc.v" in data


def test_simulate_with_a_solver_that_cannot_run_the_case(capsys):
    """A solver that does not support the model is refused with one line naming why, code 2."""
    assert main(["simulate", "ch3_case1", "--solver", "reduced", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    reason = "the reduced solver needs ideal-source GFr (level 'ideal', power filters, static L_c)"
    assert err == f"gridswarm simulate: error: {reason}"
