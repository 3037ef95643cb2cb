"""``gridswarm bench --swarm``: the whole swarm's speed, case by case, measured side by side.

Each case is a real run (``gridswarm.app.launcher``: router, recorder, bridge, agents, plant as
processes over Zenoh on loopback), read back from its summary and its MCAP:

* ``ms_per_period`` and ``rtf``: wall time per control period and sim seconds per wall second,
  from the plant's own clock over the run's last 90 % (start-up excluded);
* ``messages_per_s``: messages the recorder wrote per wall second over the same span;
* ``deadline_misses``, ``lag_p99_s`` (the worse p99 of the measurement age at the agents and the
  set-point age at the plant) and ``cpu_share`` per role (1.0 = one core).
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

from gridswarm.app.launcher import Launcher
from gridswarm.app.progress import Progress
from gridswarm.bridge.recorder import read_messages
from gridswarm.scenario import SCENARIO_DIR, Scenario, feeders, load_scenario


@dataclasses.dataclass(frozen=True)
class Case:
    name: str
    scenario: str  # a shipped name, TOML text (the processes read it from a file), or "ring:<n feeders>"
    mode: str
    duration_s: float
    scale: float = 1.0
    agents_per_process: int | None = None

    def load(self, folder: Path) -> Scenario:
        text = self.scenario
        if text.startswith("ring:"):  # n copies of the 69-bus feeder, one ring over all 7 n agents
            base = feeders.write(int(text[5:]), folder.parent / f"feeders{text[5:]}", str(SCENARIO_DIR / "ieee69.toml"))
            text = f'extends = "{base}"\n[secondary]\ngraph = "ring"\n'
        elif "\n" not in text:
            return load_scenario(text)
        path = folder.with_suffix(".toml")
        path.write_text(text)
        return load_scenario(path)


RING = f'extends = "{SCENARIO_DIR / "default.toml"}"\n[secondary]\ngraph = "ring"\n'


def default_cases(duration_s: float) -> list[Case]:
    return [
        Case("default", "default", "lockstep", duration_s),
        Case("default, agents in one process", "default", "lockstep", duration_s, agents_per_process=7),
        Case("default", "default", "realtime", duration_s),
        Case("default, scale 2", "default", "realtime", duration_s, scale=2.0),
        Case("ring 7", RING, "lockstep", duration_s),
        Case("ring 14", "ring:2", "lockstep", duration_s),
        Case("ring 28", "ring:4", "lockstep", duration_s),
        Case("ring 70", "ring:10", "lockstep", duration_s),
        Case("ieee69x10", "ieee69x10", "lockstep", duration_s),
        Case("ieee69x10, scale 0.3", "ieee69x10", "realtime", duration_s, scale=0.3),
    ]


def measure(case: Case, folder: Path) -> dict:
    sc = case.load(folder)
    res = Launcher(
        sc,
        case.mode,
        case.scale,
        out=folder,
        duration=case.duration_s,
        progress=False,
        agents_per_process=case.agents_per_process,
    ).run()
    clocks, stamps = [], []
    for topic, log_ns, _, d in read_messages(folder / "run.mcap"):
        stamps.append(log_ns)
        if topic.endswith("/plant/clock"):
            clocks.append(d)
    a, b = clocks[len(clocks) // 10], clocks[-1]
    wall = max(b["wall"] - a["wall"], 1e-9)
    in_span = sum(1 for s in stamps if a["wall"] * 1e9 <= s <= b["wall"] * 1e9)
    lag = res.get("lag") or {}
    p99 = [v.get("p99") for v in (lag.get("meas_age_at_agent_s", {}), lag.get("setpoint_age_at_plant_s", {}))]
    p99 = [x for x in p99 if x is not None]
    return dict(
        name=case.name,
        agents=len(sc.needs_swarm().agents),
        mode=case.mode,
        scale=case.scale if case.mode == "realtime" else None,
        period_s=sc.needs_swarm().plant.period_s,
        ms_per_period=round(1e3 * wall / max(b["seq"] - a["seq"], 1), 3),
        rtf=round((b["t"] - a["t"]) / wall, 3),
        messages_per_s=round(in_span / wall),
        deadline_misses=res["deadline_misses"],
        refused_setpoints=res["refused_setpoints"],
        lag_p99_s=max(p99) if p99 else None,
        cpu_share=res["cpu_share"],
        completed=res["completed"],
    )


def run(cases: list[Case] | None = None, duration_s: float = 3.0) -> dict:
    """Every case, one after the other on this machine; ``{"cases": [...]}``."""
    out = []
    with tempfile.TemporaryDirectory(prefix="gridswarm-bench-") as tmp:
        todo = cases or default_cases(duration_s)
        with Progress("swarm bench", len(todo), "cases") as bar:
            for i, case in enumerate(todo):
                bar.doing(case.name)
                out.append(measure(case, Path(tmp) / f"case{i}"))
                bar.advance()
    return {"cases": out}


def format_table(result: dict) -> str:
    rows = [
        "| case | agents | mode | ms/period | RTF | msg/s | misses | lag p99 [ms] | CPU (all roles) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for c in result["cases"]:
        mode = c["mode"] + (f" x{c['scale']:g}" if c["scale"] else "")
        lag = "" if c["lag_p99_s"] is None else f"{1e3 * c['lag_p99_s']:.1f}"
        cpu = sum(c["cpu_share"].values())
        rows.append(
            f"| {c['name']} | {c['agents']} | {mode} | {c['ms_per_period']:.2f} | {c['rtf']:.2f} | "
            f"{c['messages_per_s']} | {c['deadline_misses']} | {lag} | {cpu:.2f} |"
        )
    return "\n".join(rows)
