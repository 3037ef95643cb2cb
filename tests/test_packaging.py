"""The package as a user installs it: the sdist and the wheel (built from the sdist) hold every
module of the source tree and the shipped scenarios; in a new virtual environment (its own
interpreter, no editable finder) the wheel puts one package, ``gridswarm``, at the top of
site-packages, and ``gridswarm`` runs from a folder outside the checkout.

The new venv takes the dependencies from the test environment's site-packages through a path
file, after its own (a path file adds folders to the path but runs none of their path files, so
the test environment's editable finder stays off), and ``pip check`` holds them to the versions
the wheel declares: the same check as a full install, without 1.5 GB of copies."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import time
import zipfile
from pathlib import Path

import pytest

import gridswarm
from gridswarm.scenario import SCENARIO_DIR

ROOT = SCENARIO_DIR.parent  # the checkout (SCENARIO_DIR is its scenarios/, the target of gridswarm/scenarios)
PACKAGE = ROOT / "gridswarm"


def source_files() -> set[str]:
    """The files the package ships, as paths inside the wheel: every module under gridswarm/ (its
    links to the top-level folders followed) and the shipped scenarios with their CSV tables."""
    out = set()
    for folder, dirs, files in os.walk(PACKAGE, followlinks=True):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        rel = Path(folder).relative_to(ROOT)
        out |= {(rel / f).as_posix() for f in files if f.endswith(".py")}
    out |= {f"gridswarm/scenarios/{p.relative_to(SCENARIO_DIR).as_posix()}" for p in SCENARIO_DIR.glob("*.toml")}
    out |= {f"gridswarm/scenarios/{p.relative_to(SCENARIO_DIR).as_posix()}" for p in SCENARIO_DIR.glob("data/*/*.csv")}
    return out


def _run(cmd, timeout, **kw) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kw)
    assert done.returncode == 0, f"{' '.join(map(str, cmd))}: exit {done.returncode}\n{done.stderr[-3000:]}"
    return done


@pytest.mark.slow
def test_the_wheel_installs_into_a_new_venv_and_runs(tmp_path):
    took = {}
    t0 = time.monotonic()
    dist = tmp_path / "dist"
    _run([sys.executable, "-m", "build", "--outdir", str(dist), str(ROOT)], 600)  # the sdist, then the wheel from it
    took["build"] = time.monotonic() - t0
    (wheel,) = dist.glob(f"gridswarm-{gridswarm.__version__}-*.whl")
    (sdist,) = dist.glob(f"gridswarm-{gridswarm.__version__}.tar.gz")

    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
    info = f"gridswarm-{gridswarm.__version__}.dist-info"
    assert {n.split("/")[0] for n in names} == {"gridswarm", info}
    shipped = {n for n in names if not n.startswith(info)}
    assert shipped == source_files(), "the wheel's files differ from the source tree's"
    assert "gridswarm/scenario/__init__.py" in shipped and "gridswarm/plant/solvers/emt.py" in shipped
    with tarfile.open(sdist) as t:
        top = f"gridswarm-{gridswarm.__version__}/"
        members = {m.name.removeprefix(top) for m in t.getmembers() if m.isfile()}
    assert shipped <= members and {"pyproject.toml", "README.md", "LICENSE"} <= members
    assert not {m.split("/")[0] for m in members} & {"plant", "agents", "dso", "bridge", "scenarios"}

    t0 = time.monotonic()
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], 300)
    try:
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
        py = venv / "bin" / "python"
        _run([py, "-m", "pip", "install", "-q", "--no-compile", "--no-deps", str(wheel)], 300, env=env)
        (site,) = (venv / "lib").glob("python3*/site-packages")
        deps = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
        (site / "zz_test_dependencies.pth").write_text("".join(f"{d}\n" for d in sorted(deps)))
        _run([py, "-m", "pip", "check"], 120, env=env)
        took["venv and pip install"] = time.monotonic() - t0

        # from a folder outside the checkout, with the new venv's interpreter and nothing else on the path
        work = tmp_path / "work"
        work.mkdir()
        env = {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "HOME": str(tmp_path), "OMP_NUM_THREADS": "1"}
        env |= {k: v for k, v in os.environ.items() if k.startswith("XDG_")}
        code = (
            "import sys, gridswarm, gridswarm.scenario as s\n"
            "print(gridswarm.__file__); print(s.SCENARIO_DIR)\n"
            "print(any('editable' in type(f).__name__.lower() or 'editable' in repr(f) for f in sys.meta_path))"
        )
        where, scenarios, editable = _run([py, "-c", code], 60, cwd=work, env=env).stdout.split()
        assert Path(where) == site / "gridswarm" / "__init__.py" and Path(scenarios) == site / "gridswarm" / "scenarios"
        assert editable == "False" and not list(site.glob("__editable__*"))
        assert not {p.name for p in site.iterdir()} & {"plant", "agents", "bridge", "dso", "scenarios"}

        gs = str(venv / "bin" / "gridswarm")
        assert _run([gs, "--version"], 60, cwd=work, env=env).stdout.split() == ["gridswarm", gridswarm.__version__]
        flow = json.loads(_run([gs, "powerflow", "default", "--json"], 120, cwd=work, env=env).stdout)
        assert flow["converged"] is True
        t0 = time.monotonic()
        summary = json.loads(_run([gs, "run", "default", "--duration", "1", "--json"], 600, cwd=work, env=env).stdout)
        took["gridswarm run default --duration 1"] = time.monotonic() - t0
        assert summary["completed"] and summary["sim_s"] == 1.0 and summary["mode"] == "lockstep"
        (folder,) = (work / "runs").iterdir()
        assert {"run.mcap", "summary.json", "scenario.toml"} <= {p.name for p in folder.iterdir()}
        print(", ".join(f"{k}: {v:.0f} s" for k, v in took.items()))
    finally:
        shutil.rmtree(venv)
