"""Bad input, as a user types it: one line naming what is wrong, the right exit status, nothing
started and nothing already recorded lost; legal but suspect cases get a warning."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gridswarm.app.cli import main, parser
from gridswarm.scenario import SCENARIO_DIR

CASE = """\
[bases]
s_va = 1e6
v_v = 1e3

[network]
units = "pu"
branches = [
    {{ from = 1, to = 2, r_pu = 0.01, x_pu = 1.0 }},
    {{ from = 2, to = 3, r_pu = 0.01, x_pu = 0.1, closed = false }},
]

[loads]
units = "pu"
table = [{{ bus = 2, p_pu = {p}, q_pu = 0.0, constant_power = {cp} }}, {{ bus = 3, p_pu = 0.1, q_pu = 0.0 }}]

[grid]
bus = 1
r = 0.0
x = 0.001
"""


def one_line(capsys, verb: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"gridswarm {verb}: error: ")
    return err[0]


@pytest.mark.parametrize(
    "argv, words",
    [
        (["run", "--duration", "-1"], "--duration must be > 0"),
        (["simulate", "ch3_case1", "--duration", "-1"], "--duration must be > 0"),
        (["simulate", "ch3_case1", "--step", "0"], "--step must be > 0"),
        (["run", "--scale", "0"], "--scale must be > 0"),
        (["run", "no_such_case"], "no such scenario"),
        (["run", "--mode", "fast"], "invalid choice"),
        (["links", "show"], "no run in progress"),
        (["links", "cut", "3->4", "--run", "nobody"], "no run 'nobody' in progress"),
    ],
)
def test_bad_input_is_one_line_with_status_2(capsys, argv, words):
    assert _main(argv) == 2
    line = one_line(capsys, argv[0])
    assert words in line, line


def _main(argv) -> int:
    try:
        return main(argv)
    except SystemExit as exc:  # argparse's own errors end in SystemExit(2)
        return exc.code


def test_out_that_cannot_be_written(capsys, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    assert main(["run", "--duration", "1", "--out", str(blocker / "run")]) == 2
    assert "cannot write there" in one_line(capsys, "run")


def test_an_earlier_run_is_never_overwritten(capsys, tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    (old / "run.mcap").write_bytes(b"6 MB of an earlier run")
    assert main(["run", "--duration", "1", "--out", str(old)]) == 2
    line = one_line(capsys, "run")
    assert "holds an earlier run" in line and "--force" in line
    assert (old / "run.mcap").read_bytes() == b"6 MB of an earlier run"


def test_powerflow_warns_about_low_voltage_and_unserved_loads(tmp_path, capsys):
    path = tmp_path / "weak.toml"
    path.write_text(CASE.format(p=40.0, cp="false"))  # 0.025 pu of impedance behind 1 pu of reactance
    assert main(["powerflow", str(path), "--json"]) == 0
    err = capsys.readouterr().err
    assert "1 bus voltage(s) below the 0.9 pu band: bus 2 at 0.025 pu" in err
    assert "1 load(s) in islands without a source, unserved at 0 V: L3" in err


def test_powerflow_that_does_not_converge_is_one_line(tmp_path, capsys):
    path = tmp_path / "collapse.toml"
    path.write_text(CASE.format(p=5.0, cp="true"))  # 5 pu of constant power through 1 pu of reactance
    assert main(["powerflow", str(path)]) == 1
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and "did not converge" in line


def test_links_after_the_run_has_ended_prints_no_rust_paths(capsys):
    assert main(["links", "show", "--run", "gone", "--endpoint", "tcp/127.0.0.1:9"]) == 1
    out = capsys.readouterr()
    assert out.out == "" and ".rs" not in out.err and "cannot reach the Zenoh router" in out.err


def test_every_verb_says_what_it_does_and_what_json_prints():
    p = parser()
    verbs = p._subparsers._group_actions[0].choices  # noqa: SLF001 - argparse keeps them there only
    for name, sub in verbs.items():
        text = sub.format_help()
        assert len(sub.description.split(".")[0]) > 10, name
        if any("--json" in a.option_strings for a in sub._actions):
            assert "--json prints" in text, name
        if any(a.dest == "scenario" and not a.option_strings for a in sub._actions):
            assert "gridswarm scenarios lists them" in text, name
            assert "appA_case1_exact" not in text, name  # the names are the scenarios verb's, not every verb's


def test_the_top_level_help_is_plain_text():
    assert "``" not in parser().format_help()


def test_a_verb_without_scenario_runs_the_default_its_help_names():
    """`gridswarm run` and `gridswarm dispatch` with no SCENARIO: the help's default is a shipped
    scenario fit for the verb (dispatch's has a [dispatch] section)."""
    from gridswarm.app.cli import DISPATCH_DEFAULT, RUN_DEFAULT
    from gridswarm.scenario import load_scenario

    verbs = parser()._subparsers._group_actions[0].choices  # noqa: SLF001
    for name, default in (("run", RUN_DEFAULT), ("dispatch", DISPATCH_DEFAULT)):
        assert f"(default: {default})" in " ".join(verbs[name].format_help().split()), name
    assert load_scenario(DISPATCH_DEFAULT).dispatch is not None
    load_scenario(RUN_DEFAULT).needs_swarm()


def test_help_runs_as_a_command():
    """The console entry point and ``python -m gridswarm`` are the same front-end."""
    out = subprocess.run([sys.executable, "-m", "gridswarm", "--help"], capture_output=True, text=True, check=True)
    assert "run" in out.stdout and "replay" in out.stdout


def test_output_into_a_closed_pipe_is_no_traceback():
    """``gridswarm scenarios --json | head -1``: the reader goes away before the output is written
    (here: before it starts); the command stops quietly with 141, as a shell tool does."""
    r, w = os.pipe()
    os.close(r)
    cmd = [sys.executable, "-m", "gridswarm", "scenarios", "--json"]
    try:
        done = subprocess.run(cmd, stdout=w, stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(w)
    assert (done.returncode, done.stderr) == (141, "")


def gridswarm(*args, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "gridswarm", *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def _load_case(tmp_path, p: str):
    path = tmp_path / "load.toml"
    path.write_text(
        f'extends = "{SCENARIO_DIR / "default.toml"}"\n[loads]\nunits = "pu"\n'
        f"table = [{{ bus = 1, p_pu = {p}, q_pu = 0.0 }}]\n"
    )
    return path


@pytest.mark.slow
@pytest.mark.parametrize(
    "args, word",
    [
        (["--seed", "-1"], "--seed must be an integer in [0, 2**63)"),
        (["--agents-per-process", "0"], "--agents-per-process must be >= 1"),
        ("nan", "must be finite"),
        ("1e6", "the power flow did not converge"),
    ],
)
def test_bad_run_input_is_refused_before_anything_starts(tmp_path, args, word):
    """Nothing is started and no run folder made: one line, exit status 2."""
    scenario = ["default"] if isinstance(args, list) else [_load_case(tmp_path, args)]
    out = tmp_path / "run"
    p = gridswarm("run", *scenario, *(args if isinstance(args, list) else []), "--duration", "1", "--out", out)
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and word in err[0], p.stderr
    assert not out.exists()


@pytest.mark.slow
def test_deploy_into_a_folder_it_cannot_write(tmp_path):
    p = gridswarm("deploy", "default", "--out", "/proc/self/nope")
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [
        "gridswarm deploy: error: --out /proc/self/nope: cannot write there (No such file or directory)"
    ], p.stderr


def _interrupt(cmd: list, when) -> subprocess.CompletedProcess:
    """``cmd`` with SIGINT (a Ctrl-C) once ``when()``; SIGINT as a terminal gives it, not inherited as ignored."""
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 30
    while not when() and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


@pytest.mark.slow
@pytest.mark.zenoh
def test_ctrl_c_while_the_command_still_loads(tmp_path):
    t0 = time.monotonic()
    p = _interrupt(
        [sys.executable, "-m", "gridswarm", "run", "--out", tmp_path / "run"], lambda: time.monotonic() - t0 > 0.2
    )
    assert p.returncode == 130 and "Traceback" not in p.stderr and "interrupted" in p.stderr, p.stderr


@pytest.mark.slow
@pytest.mark.zenoh
def test_ctrl_c_before_the_recorder_names_no_recording(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "gridswarm", "run", "--duration", "1", "--out", out]
    p = _interrupt(cmd, lambda: (out / "logs" / "router.log").exists())
    assert p.returncode == 130 and "Traceback" not in p.stderr, p.stderr
    wrote = [line.split("wrote ", 1)[1] for line in p.stdout.splitlines() if "wrote " in line]
    assert wrote and all(Path(f).exists() for f in wrote), wrote


@pytest.mark.slow
@pytest.mark.zenoh
def test_the_run_folder_is_this_users_only(tmp_path):
    """The recording, the logs and the run's credentials: 0700 on the folder (docs/security.md)."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "gridswarm", "run", "--duration", "1", "--out", out]
    p = _interrupt(cmd, lambda: (out / "logs" / "router.log").exists())
    assert p.returncode == 130, p.stderr
    assert out.stat().st_mode & 0o777 == 0o700 and (out / ".zenoh").stat().st_mode & 0o777 == 0o700
