"""``gridswarm blackstart SCENARIO``: the black-start protocol alone, on the offline harness
(``app.blackstart_harness.Harness``: ideal converters, the switch topology's energisation, per-hop delays;
no plant, no processes), in seconds.

* one run: the connection order, the used graph, the switching times and the messages by type;
* ``orderings=N``: the orphan race of the t = 0 energisation (DG2 and DG3 powered together by the
  first grid action, Section 6.4): N runs, each with its own seeded order of same-instant deliveries
  and random power-up offsets of 0, 50 or 100 ms for the DGs the first step energises, counting the
  runs that end with an orphan (a powered DG whose chain of "following" does not reach the leader)
  within ``horizon_s``. The literal protocol (Algorithms 2-3 as printed) is caught in it, the
  hardened one is not (docs/blackstart.md).
"""

from __future__ import annotations

import dataclasses
import random

from gridswarm.app.blackstart_harness import Harness, HarnessConfig
from gridswarm.app.blackstart_report import label_order
from gridswarm.app.progress import Progress
from gridswarm.errors import InputError
from gridswarm.scenario import Scenario

OFFSETS_S = (0.0, 0.0, 0.05, 0.1)  # power-up offsets drawn per DG: half the time none


def _settings(sc: Scenario, protocol: str | None):
    bs = sc.blackstart
    if bs is None:
        raise InputError(f"{sc.name}: no [blackstart] section")
    if protocol is not None:
        bs = dataclasses.replace(bs, protocol=dataclasses.replace(bs.protocol, protocol=protocol, permission=""))
    return bs


def _row(r, names) -> dict:
    return dict(
        connection_order=[names[k - 1] for k in r.connection_order()],
        used_graph=[[names[j - 1], names[i - 1]] for j, i in r.used_graph()],
        orphans=[names[k - 1] for k in r.orphans()],
        switch_times_s=dict(sorted(r.switch_times.items(), key=lambda kv: kv[1])),
        dso_ended_s=r.dso_ended_at,
        messages_by_type=dict(sorted(r.totals().items(), key=lambda kv: label_order(kv[0]))),
    )


def harness_run(sc: Scenario, protocol: str | None = None, horizon_s: float | None = None) -> dict:
    """One offline run of ``sc``'s black start (``protocol`` overrides [blackstart] protocol)."""
    bs = _settings(sc, protocol)
    cfg = HarnessConfig(delay_s=bs.delay_s, dso_delay_s=bs.dso_delay_s, t_end=horizon_s or sc.run.duration)
    r = Harness.from_settings(bs, sc.needs_system(), cfg).run()
    return dict(protocol=bs.protocol.protocol, **_row(r, bs.agents))


def orphan_race(sc: Scenario, orderings: int, protocol: str | None = None, horizon_s: float = 8.0) -> dict:
    """The orphan race over ``orderings`` seeded runs of ``horizon_s`` [s] each (seeds 0..N-1)."""
    if orderings < 1:
        raise InputError(f"--orderings must be >= 1, got {orderings}")
    bs = _settings(sc, protocol)
    first = bs.plan.steps[0].switches
    feeder = bs.feeder(sc.needs_system())
    live = feeder.live(dict.fromkeys(first, True), [feeder.dg_bus[bs.leader_id]])
    together = sorted(k for k, b in feeder.dg_bus.items() if b in live and k != bs.leader_id)
    runs = []
    with Progress("orphan race", orderings, "orderings") as bar:
        for seed in range(orderings):
            rng = random.Random(seed)
            cfg = HarnessConfig(
                delay_s=bs.delay_s,
                dso_delay_s=bs.dso_delay_s,
                t_end=horizon_s,
                shuffle_seed=seed,
                power_offsets_s={k: rng.choice(OFFSETS_S) for k in together},
                stop_after_end_s=None,
            )
            r = Harness.from_settings(bs, sc.needs_system(), cfg).run()
            runs.append(dict(seed=seed, orphans=[bs.agents[k - 1] for k in r.orphans()]))
            bar.advance(note=f"{sum(1 for x in runs if x['orphans'])} with orphans")
    return dict(
        protocol=bs.protocol.protocol,
        orderings=orderings,
        horizon_s=horizon_s,
        energised_together=[bs.agents[k - 1] for k in together],
        with_orphans=sum(1 for r in runs if r["orphans"]),
        runs=runs,
    )
