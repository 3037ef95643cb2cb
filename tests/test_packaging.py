"""A non-editable install puts one package, ``gridswarm``, at the top of site-packages (no
``plant``, ``agents``, ``bridge`` or ``dso`` to collide with other distributions), with its
shipped scenarios, and it runs from there."""

import subprocess
import sys
import zipfile

import pytest

from gridswarm.scenario import SCENARIO_DIR

ROOT = SCENARIO_DIR.parent


@pytest.mark.slow
def test_install_leaves_only_gridswarm_at_the_top(tmp_path):
    wheels, target = tmp_path / "wheels", tmp_path / "site-packages"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (wheel,) = wheels.glob("gridswarm-*.whl")
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    assert {n.split("/")[0] for n in names} == {"gridswarm", f"{wheel.name.split('-py3')[0]}.dist-info"}
    assert "gridswarm/scenarios/default.toml" in names and "gridswarm/scenarios/data/ieee69/branches.csv" in names
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True,
        capture_output=True,
    )
    tops = {p.name for p in target.iterdir()}
    assert not tops & {"plant", "agents", "bridge", "dso", "scenarios"} and "gridswarm" in tops
    # the installed copy (first on the path; not run from the checkout) loads its own shipped scenarios
    code = (
        "import gridswarm.scenario as s; sc = s.load_scenario('default'); "
        "print(s.SCENARIO_DIR); print(len(sc.swarm.agents))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
        cwd=tmp_path,
        check=True,
        capture_output=True,
        text=True,
    ).stdout.split()
    assert out == [str(target / "gridswarm" / "scenarios"), "7"]
