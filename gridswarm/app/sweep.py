"""``gridswarm sweep``: a family of runs on Dask (docs/sweeps.md).

The grid is the cartesian product of the ``--set`` lists (``links.delay_s=0.01,0.02``, or
``START:STOP:STEP``), times the seeds 0..N-1 of the link emulator. The runs go to
``dask.distributed``: a ``LocalCluster`` of N worker processes (one run at a time each) by
default, or the scheduler a user started with ``dask scheduler`` / ``dask worker`` on several
machines.

* Each run's scenario (the base with its overrides) is made and validated here, on the client: a
  bad value fails its run at once (status "failed", the one-line error), not the sweep. It travels
  to the worker as one TOML text (``Scenario.to_toml``, CSV tables included), so a worker needs
  gridswarm (the same version: a run checks) but none of the user's files.
* On the worker, a reference run runs in the worker's process (``api.run``); a lockstep or
  realtime run is a ``gridswarm run`` process of its own, exactly the single run, with its own
  launcher, run id and router port (several on one host never collide: ``Launcher.start_router``).
  A run that raises, or ends without completing, fails alone; the others go on.
* Each run has its folder ``DIR/<id>`` on the worker's machine (summary.json, scenario.toml, and
  for a swarm run run.mcap and logs/). The id is a hash of the base scenario, the run's
  parameters, the mode and the duration: the same run has the same id in every sweep, and
  ``--resume`` skips the ids that finished.
* ``DIR/runs.jsonl`` gets one line per finished run as it comes in (a sweep cut short keeps
  them); ``DIR/results.parquet`` and ``DIR/results.csv`` one row per run of the sweep: id,
  status, error, worker, wall_s, out, the parameters (by their path, and ``seed``), then the
  summary's values (nested ones by dotted name, ``sync.sync_time_s``; a list of plain values,
  ``blackstart.orphans``, as JSON text).
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import gridswarm
from gridswarm.app.progress import Progress
from gridswarm.errors import GridswarmError, InputError, RunError
from gridswarm.scenario import Scenario, ScenarioError, load_scenario, load_scenario_text, tomltext
from gridswarm.scenario.source import Override, parse_value

MODES = ("lockstep", "realtime", "reference")
JOURNAL, RESULTS = "runs.jsonl", "results"
POLL = 0.5  # [wall s] how often a worker waits on a swarm run's process between looks


@dataclass(frozen=True)
class Point:
    """One run of the grid: its id and its parameters (path -> value, and "seed")."""

    id: str
    params: dict


def parse_values(text: str) -> list:
    """The values of a sweep's ``--set KEY=TEXT``: TOML values separated by commas (outside
    brackets and quotes: ``[1, 2],[3, 4]``; a bare word is a string), each value or ``START:STOP:STEP``
    (numbers, the stop included)."""
    out = []
    for item in _split(text):
        parts = item.split(":")
        nums = [parse_value(p) for p in parts] if len(parts) == 3 else []
        if nums and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in nums):
            a, b, c = nums
            if not (c > 0 and b >= a):
                raise InputError(f"--set {text}: a range START:STOP:STEP needs STOP >= START and STEP > 0")
            out += [round(a + i * c, 12) for i in range(int((b - a) / c + 1e-9) + 1)]
        else:
            out.append(parse_value(item))
    return out


def _split(text: str) -> list[str]:
    items, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(cur.strip())
            cur = ""
            continue
        cur += ch
    return [*items, cur.strip()]


def parse_sets(texts: list[str]) -> dict[str, list]:
    """``--set KEY=V1,V2,...`` options -> {key: [values]} (a key given twice: its last list)."""
    from gridswarm.scenario.source import parse_set

    out = {}
    for text in texts:
        path, vals = parse_set(text)
        out[path] = parse_values(vals)
    return out


def grid(sc: Scenario, sets: dict[str, list], seeds: int, mode: str, duration: float | None) -> list[Point]:
    """The runs: every combination of the values of ``sets`` (in the order given), each with seeds
    0..seeds-1; a combination given twice runs once."""
    if seeds < 1:
        raise InputError(f"--seeds must be >= 1, got {seeds}")
    for key, vals in sets.items():
        if not vals:
            raise InputError(f"--set {key}=: no values")
        Override(key, vals[0])  # a malformed path is the sweep's error; the values are each run's
    base = sc.to_toml()
    points: dict[str, Point] = {}
    for combo in itertools.product(*sets.values()):
        for seed in range(seeds):
            params = {**dict(zip(sets, combo)), "seed": seed}
            key = json.dumps(dict(scenario=base, params=params, mode=mode, duration=duration), sort_keys=True)
            pid = hashlib.sha1(key.encode()).hexdigest()[:12]
            points.setdefault(pid, Point(pid, params))
    return list(points.values())


@dataclass
class SweepResult:
    """The runs of a sweep (``rows``, in grid order) and where they ran."""

    scheduler: str | None  # None: nothing was left to run
    folder: Path
    rows: list[dict]
    engine: str = "dask"

    @property
    def failed(self) -> list[dict]:
        return [r for r in self.rows if r["status"] != "done"]

    def to_json(self) -> dict:
        keys = ("id", "params", "status", "error", "worker", "wall_s", "summary", "out")
        return dict(engine=self.engine, scheduler=self.scheduler, runs=[{k: r.get(k) for k in keys} for r in self.rows])

    def table(self):
        """One row per run (the columns of results.parquet) as a pandas DataFrame."""
        import pandas as pd

        params = list(dict.fromkeys(k for r in self.rows for k in r["params"]))
        recs = []
        for r in self.rows:
            rec = {k: r.get(k) for k in ("id", "status", "error", "worker", "wall_s", "out")}
            rec.update({k: r["params"].get(k) for k in params})
            rec.update({k: v for k, v in _values(r.get("summary") or {}).items() if k not in rec})
            recs.append(rec)
        df = pd.DataFrame(recs)
        for k in params:  # a column of mixed types (or of lists) as TOML text, one type per column
            if len({type(v) for v in df[k]}) > 1 or isinstance(df[k].iloc[0], (list, dict)):
                df[k] = [tomltext.value(v) for v in df[k]]
        for k in df.columns[6 + len(params) :]:  # the summary's: one type per column (Parquet's rule)
            kinds = {_kind(v) for v in df[k] if v is not None and v == v}
            if len(kinds) > 1:
                df[k] = [None if v is None or v != v else json.dumps(v) for v in df[k]]
        return df


def _values(d: dict, prefix: str = "") -> dict:
    """The plain values of a summary (numbers, booleans, strings, nulls), nested ones by dotted
    name; a list of plain values as JSON text (``blackstart.orphans``: '["DG2", "DG3"]')."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_values(v, f"{prefix}{k}."))
        elif v is None or isinstance(v, (int, float, str)):
            out[f"{prefix}{k}"] = v
        elif isinstance(v, list) and all(x is None or isinstance(x, (int, float, str)) for x in v):
            out[f"{prefix}{k}"] = json.dumps(v)
    return out


def _kind(v) -> str:
    return "bool" if isinstance(v, bool) else "str" if isinstance(v, str) else "number"


def sweep(
    sc: Scenario,
    sets: dict[str, list],
    *,
    seeds: int = 1,
    mode: str | None = None,
    duration: float | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    out: Path | None = None,
    resume: bool = False,
    progress: bool = False,
) -> SweepResult:
    """Run the grid of ``sets`` x ``seeds`` (module docstring) in ``mode`` (default: the scenario's
    [plant] mode; "reference" for the in-process reference) for ``duration`` [s] (default: the
    scenario's), on ``workers`` local worker processes (default: one per core, one for realtime
    runs, which need the machine to themselves) or on the Dask scheduler at ``scheduler``."""
    mode = mode or sc.needs_swarm().plant.mode
    if mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if duration is not None and not duration > 0:
        raise InputError(f"--duration must be > 0 s, got {duration!r}")
    if workers is not None and scheduler is not None:
        raise InputError("--workers starts a local cluster, --scheduler uses a running one: give one of them")
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    folder = Path(out) if out else Path("sweeps") / f"{sc.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    folder = folder.resolve()
    journal = folder / JOURNAL
    if journal.exists() and not resume:
        raise InputError(f"--out {folder}: holds a sweep; --resume goes on with it, or choose a new folder")
    points = grid(sc, sets, seeds, mode, duration)
    earlier = _read_journal(journal) if resume else {}
    rows = {p.id: earlier[p.id] for p in points if earlier.get(p.id, {}).get("status") == "done"}
    todo, bad = [], []
    for p in points:
        if p.id in rows:
            continue
        try:
            todo.append((p, load_scenario(sc, {k: v for k, v in p.params.items() if k != "seed"}).to_toml()))
        except ScenarioError as exc:
            bad.append((p, exc))
    if bad and not todo and not rows:
        raise bad[0][1]  # no value of the sweep makes a scenario: nothing to run
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {folder}: cannot write there ({exc.strerror})") from None
    for p, exc in bad:
        rows[p.id] = _record(journal, p, folder, dict(status="failed", error=str(exc)))
    address = None
    try:
        address = _run_all(todo, mode, duration, folder, journal, rows, workers, scheduler, progress) if todo else None
    finally:  # also when cut short: the table of what has finished
        result = SweepResult(address, folder, [rows[p.id] for p in points if p.id in rows])
        df = result.table()
        df.to_parquet(folder / f"{RESULTS}.parquet", index=False)
        df.to_csv(folder / f"{RESULTS}.csv", index=False)
    return result


def _run_all(todo, mode, duration, folder: Path, journal: Path, rows: dict, workers, scheduler, progress) -> str:
    """Submit every run, record each as it finishes; the scheduler's address."""
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot reach it ({exc})") from None
    else:
        n = workers or (1 if mode == "realtime" else os.cpu_count() or 1)
        with _workers_ignore_sigint():  # Ctrl-C is the client's: it stops the runs and the workers in order
            cluster = LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=logging.ERROR
            )
        client = Client(cluster)
    address = client.scheduler.address
    futures = {}
    try:
        for p, text in todo:
            seed = p.params["seed"]
            fut = client.submit(
                run_point, text, seed, mode, duration, str(folder / p.id), gridswarm.__version__, key=f"run-{p.id}"
            )
            futures[fut] = p
        with Progress("sweep", len(futures), "runs", show=progress, delay_s=0) as bar:
            failed = 0
            for fut in as_completed(futures):
                p = futures[fut]
                try:
                    res = fut.result()
                except Exception as exc:  # the worker died, the task could not be sent back
                    res = dict(status="failed", error=_one_line(exc))
                rows[p.id] = _record(journal, p, folder, res)
                failed += rows[p.id]["status"] != "done"
                bar.advance(note=f"{failed} failed" if failed else None)
    finally:
        client.cancel(list(futures))
        client.close()
        if cluster is not None:
            cluster.close()
    return address


@contextlib.contextmanager
def _workers_ignore_sigint():
    """SIGINT ignored while the local workers are spawned (they inherit it): the terminal's Ctrl-C
    goes to the whole process group, and the workers must leave it to the client."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _record(journal: Path, p: Point, folder: Path, res: dict) -> dict:
    row = dict(id=p.id, params=p.params, status="failed", error=None, worker=None, wall_s=None, summary={})
    row.update(res, out=str(folder / p.id))
    with open(journal, "a") as f:
        f.write(json.dumps(row) + "\n")
    return row


def _read_journal(journal: Path) -> dict[str, dict]:
    rows = {}
    if journal.exists():
        for line in journal.read_text().splitlines():
            try:
                row = json.loads(line)
                rows[row["id"]] = row
            except (ValueError, KeyError, TypeError):
                continue  # a line cut short when the sweep was killed
    return rows


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    msg = text[0] if text else ""
    return msg if isinstance(exc, GridswarmError) else f"{type(exc).__name__}: {msg}"


# -- on the worker -----------------------------------------------------------------------------


def run_point(text: str, seed: int, mode: str, duration: float | None, folder: str, version: str) -> dict:
    """One run of a sweep, on a worker: its status ("done" or "failed"), the one-line error, the
    worker's address, the wall time and the run's summary. Never raises for the run's own faults."""
    t0 = time.monotonic()
    res: dict = dict(status="failed", error=None, worker=_worker_address(), summary={})
    out = Path(folder)
    try:
        if version != gridswarm.__version__:
            raise RunError(f"this worker has gridswarm {gridswarm.__version__}, the sweep {version}")
        shutil.rmtree(out, ignore_errors=True)  # an earlier attempt of this run (the folder is the sweep's)
        out.mkdir(parents=True)
        if mode == "reference":
            from gridswarm.app import api

            sc = load_scenario_text(text, out / "scenario.toml")
            res["summary"] = api.run(sc, "reference", duration, out, seed=seed).summary
        else:
            res["summary"] = _swarm_run(text, seed, mode, duration, out)
        s = res["summary"]
        if s.get("completed") and not s.get("interrupted"):
            res["status"] = "done"
        else:
            res["error"] = s.get("ended_by") or "the run did not complete"
    except Exception as exc:
        res["error"] = _one_line(exc)
        if not isinstance(exc, GridswarmError) and out.is_dir():
            (out / "error.log").write_text(traceback.format_exc())
    res["wall_s"] = round(time.monotonic() - t0, 3)
    return res


def _swarm_run(text: str, seed: int, mode: str, duration: float | None, out: Path) -> dict:
    """``gridswarm run`` as a process of its own (its launcher traps signals, which a worker's
    thread cannot); its summary. Stopped (SIGTERM: the launcher stops its processes) when the
    sweep no longer wants it."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "scenario.toml"
        path.write_text(text)
        cmd = [sys.executable, "-m", "gridswarm", "run", str(path), "--mode", mode, "--seed", str(seed)]
        cmd += ["--out", str(out), "--force", "--json"] + (["--duration", repr(duration)] if duration else [])
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        stopped = False
        while True:
            try:
                stdout, stderr = proc.communicate(timeout=POLL)
                break
            except subprocess.TimeoutExpired:
                if not stopped and _abandoned():
                    proc.terminate()
                    stopped = True
    if stdout.strip():
        try:
            return json.loads(stdout)
        except ValueError:
            pass
    last = stderr.strip().splitlines()[-1:] or [f"exit status {proc.returncode}"]
    raise RunError(f"gridswarm run: {last[0].removeprefix('gridswarm run: ')}")


def _worker_address() -> str | None:
    from distributed import get_worker

    try:
        return get_worker().address
    except ValueError:  # not on a worker
        return None


def _abandoned() -> bool:
    """Whether the sweep no longer wants this task: the client cancelled it, or the worker is closing."""
    from distributed import get_worker
    from distributed.core import Status

    try:
        w = get_worker()
    except ValueError:
        return False
    if w.status not in (Status.running, Status.paused):
        return True
    ts = w.state.tasks.get(w.get_current_task())
    return ts is None or ts.state not in ("executing", "long-running")


# -- the plot ----------------------------------------------------------------------------------


def plot(result: SweepResult, metric: str, path: Path | None = None) -> Path:
    """``metric`` (a summary number, e.g. "freq_error_pu") against the first swept parameter: each
    run a point, the mean over the seeds a line, one line per combination of the other
    parameters. Written to ``path`` (default DIR/<metric>.png)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    df = result.table()
    done = df[df["status"] == "done"]
    params = [k for k in result.rows[0]["params"] if k != "seed"] if result.rows else []
    numbers = [c for c in df.columns[6:] if c not in params and c != "seed" and df[c].dtype.kind in "fiu"]
    if metric not in numbers:
        raise InputError(f"--plot {metric}: not a number of the summaries (e.g. {', '.join(numbers[:10])})")
    x = params[0] if params else "seed"
    others = params[1:]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    groups = done.groupby(others, dropna=False) if others else [((), done)]
    for key, g in groups:
        values = key if isinstance(key, tuple) else (key,)
        xs = g[x].tolist()
        numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs)
        names = sorted(set(map(str, xs)))
        pos = np.asarray(xs, float) if numeric else np.array([names.index(str(v)) for v in xs], float)
        ys = g[metric].astype(float).to_numpy()
        at = np.unique(pos)
        label = ", ".join(f"{k} = {v}" for k, v in zip(others, values))
        (line,) = ax.plot(at, [ys[pos == a].mean() for a in at], "-", label=label)
        ax.plot(pos, ys, "o", alpha=0.5, color=line.get_color())
        if not numeric:
            ax.set_xticks(range(len(names)), names)
    ax.set_xlabel(x)
    ax.set_ylabel(metric)
    failed = f" ({len(df) - len(done)} failed)" if len(done) < len(df) else ""
    ax.set_title(f"{metric} over {len(done)} runs{failed}")
    ax.grid(True, alpha=0.3)
    if others:
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = path or result.folder / f"{metric}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
