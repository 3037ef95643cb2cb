"""Chapter 4 analysis: the synchronisation PI on the two-DG model (Figs. 4.5, 4.6) and the eigenvalues
of the linearised microgrid with the synchronisation loop closed, swept over m_D (Fig. 4.7).

Two studies, each with a ``report``-style entry point returning a JSON-able dict (and optional
PNGs, matplotlib Agg, in a folder):

* :func:`sync_sweeps` (Section 4.4, Figs. 4.5, 4.6 dashed): the reduced two-DG model of Fig. 4.4
  (``agents.sync_design``), the PI designed by (4.23)-(4.27) over a grid of crossover omega_0 and
  phase margin phi_m (Fig. 4.5a-d), over the link delay T_d and omega_0 at phi_m = 60 deg
  (Fig. 4.5e-f), each with and without the derivative droop, and the scenario's own gains over m_D
  (Fig. 4.6, the simplified model only: the detailed curve needs the time-domain run of the whole
  microgrid). The metrics are the synchronisation time (|theta_diff| < 2 deg for good) and the peak
  of the pair's power |P_12|.
* :func:`md_sweep` (Section 4.5.2, Fig. 4.7): the exact linearisation of the plant, the followers'
  consensus (4.5) and every agent's secondary law read off ``consensus_rates``, a Pade block per
  delayed (link, signal), and the leader's frequency set point driven by its synchronisation PI
  (4.10) on theta_diff (``agents.sync.sync_pi_state_space``, read off the law) through a Pade block
  for the PCC measurement's link (``closed_loop.drive_setpoint``). Swept over m_D: the stability
  limit and the modes that m_D moves, with their damping.

Operating point of the eigenvalue study (our choice: the thesis does not say where it linearises):
the end of the synchronisation, i.e. the islanded microgrid turning at the grid's frequency
(1 pu) with the contactor open, theta_diff = 0 and the leader's set point where the PI has put it.
A droop-only island (the 4-DG case) gets its set points raised uniformly until its power flow runs
at 1 pu; a sharing island (the 69-bus case) is there already. The frame is the fixed common frame
(the one a main grid needs): the grid's phasor is then constant and theta_diff = theta_g -
theta_pcc, with theta_pcc the angle of the MG-side voltage at the contactor. Without the sync loop
the fixed frame has the rotation symmetry of the angles (a zero eigenvalue); the sync PI removes it.

Units: the thesis's (m_D in rad/W, P in W, times in s) at the interface, pu inside.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from gridswarm.agents.sync import sync_gains, sync_pi_state_space
from gridswarm.agents.sync_design import (
    InfeasibleDesign,
    TwoDGPlant,
    design_pi,
    margins,
    peak_abs,
    simulate_two_dg,
    sync_time,
)
from gridswarm.app.analyze import GROUPS, LAW_OUTPUTS, element_of, kcl_basis, restricted_modes
from gridswarm.app.closed_loop import LinearModel, closed_loop, drive_setpoint, max_real, structural
from gridswarm.app.progress import Progress
from gridswarm.app.tables import num, table
from gridswarm.errors import InputError
from gridswarm.plant import powerflow
from gridswarm.plant.linear.modal import phase_magnitude, root_locus
from gridswarm.plant.linear.statespace import linearize
from gridswarm.plant.model import Model
from gridswarm.scenario import LinkParams, Links, Scenario, load_scenario, resolve_scenario

# What the thesis states in words or numbers (the figures themselves are lost from the text).
THESIS = {
    "m_d_rad_per_w": 5.33e-5,  # Table 4.3, Section 4.5.2
    "m_d_limit_rad_per_w": 6.7e-5,  # Section 4.5.2: "stable if m_D <= 6.7e-5 rad/W"
    "zeta_3_4": 0.5,  # Section 4.5.2: <3> and <4> "both with damping factors of around 0.5"
    "peak_reduction": "halved by m_D = 5.33e-5, sync time almost unaffected (Section 4.4.2)",
    "omega_0_range_rad_s": [0.5, 1.5],  # Fig. 4.5
    "phi_m_range_deg": [50.0, 80.0],
}
THESIS_M_D = THESIS["m_d_rad_per_w"]


def _load(scenario) -> Scenario:
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(resolve_scenario(scenario))
    if sc.sync is None:
        raise InputError(f"{sc.name}: the re-synchronisation analysis needs a [sync] section")
    if sc.needs_system().grid is None:
        raise InputError(f"{sc.name}: the re-synchronisation analysis needs a main grid ([grid])")
    return sc


def _finite(x: float) -> float | None:
    """JSON has no infinity: an unsynchronised run's time becomes null."""
    return float(x) if math.isfinite(x) else None


def mean_delay_links(links: Links) -> Links:
    """``links`` with every delay replaced by its mean, delay_s + jitter_s / 2 (the link emulator's
    jitter is uniform in [0, jitter_s)): the constant delay the linear model's Pade blocks stand for."""

    def mean(p: LinkParams) -> LinkParams:
        return dataclasses.replace(p, delay_s=p.delay_s + 0.5 * p.jitter_s, jitter_s=0.0)

    return dataclasses.replace(links, default=mean(links.default), edges={k: mean(v) for k, v in links.edges.items()})


def _islanded(system):
    """The system with the contactor to the main grid open (the synchronisation's starting point)."""
    grid = dataclasses.replace(system.grid, closed=np.zeros(system.grid.n, bool))
    return dataclasses.replace(system, grid=grid)


# ----------------------------------------------------------------------------------------------
# The reduced two-DG model of a scenario (Section 4.3.4)


def design_pair(scenario) -> tuple[TwoDGPlant, dict]:
    """The two-DG model of Fig. 4.4 for a scenario: its [sync.design] pair if it has one, else the
    pair joined by a link of the communication graph with the largest delay-to-impedance ratio
    T_d / X_ij (Section 4.3.4), where X_ij is the reactance between the two converters' internal
    voltages: each one's output inductor and virtual inductance plus the network path between their
    buses (the lines only, loads and other sources left out, as in Table 4.2; our reading). Voltages
    from the islanded power flow, droops and m_D from [gfr], c_f from [secondary], the mean link delay
    from [links]. Returns (plant, description)."""
    sc = _load(scenario)
    unit = sc.sync.params.angle_unit
    if sc.sync.design is not None:
        p = sc.sync.design.plant
        return dataclasses.replace(p, angle_unit=unit), dict(source="[sync.design]", pair=None, x12_ohm=None)
    system, swarm = sc.needs_system(), sc.needs_swarm()
    b, g, net = system.bases, system.gfr, system.net
    pf = powerflow.solve(_islanded(system))
    # Reactance between buses: (e_i - e_j)^T B^+ (e_i - e_j) with B the Laplacian of 1/x over the
    # closed lines (the path reactance of a radial network).
    n = net.n_bus
    Lap = np.zeros((n, n))
    for f, t, x, closed in zip(net.br_from, net.br_to, net.br_x, net.br_closed):
        if closed:
            y = 1.0 / max(float(x), 1e-9)
            Lap[f, f] += y
            Lap[t, t] += y
            Lap[f, t] -= y
            Lap[t, f] -= y
    Lp = np.linalg.pinv(Lap)
    names = list(g.names)
    links = mean_delay_links(swarm.links)
    best = None
    for src, dst, _ in swarm.graph.edges:
        i, j = names.index(src), names.index(dst)
        e = np.zeros(n)
        e[g.bus[i]] += 1.0
        e[g.bus[j]] -= 1.0
        x_pu = float(g.l_c[i] + g.l_vi[i] + g.l_c[j] + g.l_vi[j] + e @ Lp @ e)
        t_d = links.params(src, dst).delay_s
        key = t_d / x_pu
        if best is None or key > best[0] + 1e-12:
            best = (key, i, j, x_pu, t_d)
    if best is None:
        raise InputError(f"{sc.name}: the communication graph has no link, so there is no pair to design on")
    _, i, j, x_pu, t_d = best
    to_si = b.omega_b / b.s_va  # pu droop -> rad/s/W
    plant = TwoDGPlant.from_line(
        b.v_v * abs(pf.gfr_v_o[i]),
        b.v_v * abs(pf.gfr_v_o[j]),
        x_pu * b.z_ohm,
        float(g.m_p[i]) * to_si,
        float(g.m_d[i]) / b.s_va,
        swarm.secondary.c_f,
        t_d,
        unit,
        m_p2=float(g.m_p[j]) * to_si,
        m_d2=float(g.m_d[j]) / b.s_va,
    )
    return plant, dict(
        source="largest T_d / X_ij over the graph's links", pair=[names[i], names[j]], x12_ohm=x_pu * b.z_ohm
    )


def two_dg_start(scenario) -> dict:
    """Initial conditions of the two-DG runs for a scenario: the islanded microgrid's frequency
    (its power flow with the contactor open) and the grid's, both in rad/s, and omega_b."""
    sc = _load(scenario)
    system = sc.needs_system()
    b = system.bases
    pf = powerflow.solve(_islanded(system))
    return dict(omega_star0=b.omega_b * pf.omega, omega_g=b.omega_b * float(system.grid.f_pu[0]), omega_b=b.omega_b)


def two_dg_metrics(
    plant: TwoDGPlant,
    k_ps: float,
    k_is: float,
    theta_diff0: float = math.pi,
    omega_star0: float = 2 * math.pi * 49.5,
    omega_g: float = 2 * math.pi * 50.0,
    clip_pu: float | None = None,
    omega_b: float = 2 * math.pi * 50.0,
    dt: float = 2e-4,
    t_end: float = 40.0,
    t_max: float = 160.0,
) -> tuple[float, float]:
    """(synchronisation time [s], peak |P_12| [W]) of ``simulate_two_dg`` from the given start; the
    run is lengthened (doubled, up to ``t_max``) until the angle has stayed inside the 2 deg band for
    at least the last 10 s, so that "persistent" is judged (inf if it never settles by ``t_max``)."""
    while True:
        run = simulate_two_dg(
            plant,
            k_ps,
            k_is,
            t_end=t_end,
            dt=dt,
            theta_diff0=theta_diff0,
            omega_star0=omega_star0,
            omega_g=omega_g,
            clip_pu=clip_pu,
            omega_b=omega_b,
            record_every=max(1, int(round(2e-3 / dt))),
        )
        ts = sync_time(run.t, run.theta_diff)
        if (math.isfinite(ts) and ts <= t_end - 10.0) or t_end >= t_max:
            return ts, peak_abs(run.p12)
        t_end = min(2.0 * t_end, t_max)


def _design_row(plant: TwoDGPlant, omega_0: float, phi_m_deg: float, start: dict, dt: float) -> dict:
    row = dict(omega_0=omega_0, phi_m_deg=phi_m_deg, m_d=plant.m_d1, t_d_s=plant.t_d)
    try:
        d = design_pi(plant, omega_0, math.radians(phi_m_deg))
    except InfeasibleDesign as exc:
        return dict(row, feasible=False, reason=str(exc), k_ps=None, k_is=None, sync_time_s=None, peak_w=None)
    ts, pk = two_dg_metrics(plant, d.k_ps, d.k_is, dt=dt, **start)
    return dict(row, feasible=True, reason=None, k_ps=d.k_ps, k_is=d.k_is, sync_time_s=_finite(ts), peak_w=pk)


def phase_margin_sweep(plant: TwoDGPlant, omega_0s, phi_m_degs, m_ds, start: dict | None = None, dt=2e-4) -> list:
    """Fig. 4.5a-d: one row per (m_D, omega_0, phi_m): the PI of (4.23)-(4.27) on ``plant`` (at its
    own T_d) and its synchronisation time and peak |P_12| from ``start`` (the keyword arguments of
    :func:`two_dg_metrics`; default Table 4.2's: 180 deg, MG at 49.5 Hz, grid at 50 Hz). A
    specification no PI meets is a row with ``feasible`` false and the reason."""
    start = start or {}
    grid = [(m, ph, w) for m in m_ds for ph in phi_m_degs for w in omega_0s]
    rows = []
    with Progress("Fig. 4.5 phase-margin sweep", len(grid), "designs") as bar:
        for m, ph, w in grid:
            rows.append(_design_row(dataclasses.replace(plant, m_d1=m, m_d2=m), w, ph, start, dt))
            bar.advance()
    return rows


def delay_sweep_two_dg(plant: TwoDGPlant, delays_s, omega_0s, phi_m_deg, m_ds, start=None, dt=2e-4) -> list:
    """Fig. 4.5e-f: one row per (m_D, T_d, omega_0) at the phase margin ``phi_m_deg``, the PI
    designed anew for every delay (the thesis designs for the largest expected delay)."""
    start = start or {}
    grid = [(m, td, w) for m in m_ds for td in delays_s for w in omega_0s]
    rows = []
    with Progress("Fig. 4.5 delay sweep", len(grid), "designs") as bar:
        for m, td, w in grid:
            rows.append(_design_row(dataclasses.replace(plant, m_d1=m, m_d2=m, t_d=float(td)), w, phi_m_deg, start, dt))
            bar.advance()
    return rows


def md_sweep_two_dg(plant: TwoDGPlant, k_ps: float, k_is: float, m_ds, start=None, dt=2e-4) -> list:
    """Fig. 4.6 (dashed, the simplified model): fixed gains, one row per m_D."""
    start = start or {}
    rows = []
    with Progress("Fig. 4.6 m_D sweep", len(m_ds), "runs") as bar:
        for m in m_ds:
            p = dataclasses.replace(plant, m_d1=float(m), m_d2=float(m))
            ts, pk = two_dg_metrics(p, k_ps, k_is, dt=dt, **start)
            rows.append(dict(m_d=float(m), sync_time_s=_finite(ts), peak_w=pk))
            bar.advance()
    return rows


def sync_sweeps(
    scenario,
    omega_0s=(0.5, 0.75, 1.0, 1.25, 1.5),
    phi_m_degs=(50.0, 60.0, 70.0, 80.0),
    delays_s=(0.0, 0.0032, 0.01, 0.03, 0.06, 0.1),
    delay_omega_0s=(0.5, 1.0, 1.5),
    delay_phi_m_deg: float = 60.0,
    m_d_values=(0.0, 1e-5, 2e-5, 3e-5, 4e-5, 5.33e-5, 6.7e-5, 8e-5, 1e-4),
    m_d: float | None = None,
    theta_diff0: float = math.pi,
    dt: float = 2e-4,
    plots: Path | None = None,
) -> dict:
    """The two-DG sweeps of Figs. 4.5 and 4.6 for a scenario (JSON-able).

    The pair and the start come from the scenario (``design_pair``, ``two_dg_start``): for
    ch4_two_dg_sync that is Table 4.2 (6.2832 ohm, 30 ms, MG at 49.5 Hz, grid at 50 Hz); theta_diff
    starts at ``theta_diff0`` (Table 4.2: pi). The "with m_D" rows use ``m_d`` [rad/W] (default: the
    scenario's, or Table 4.3's 5.33e-5 if the scenario has none). Keys: "pair", "start", "gains"
    (the scenario's [sync] gains on the pair, with its clip (4.28) if any: crossover, phase margin,
    synchronisation time and peak without and with m_D), "fig4_5_phase_margin", "fig4_5_delay",
    "fig4_6_m_d" (lists of rows; times in s, peaks in W, null where a run never synchronised or no
    PI meets the specification),
    "thesis". With ``plots`` a folder: fig4_5.png, fig4_5_delay.png, fig4_6.png. The full grids take
    about 40 s on one core."""
    sc = _load(scenario)
    plant, pair = design_pair(sc)
    m_with = float(m_d) if m_d is not None else (plant.m_d1 if plant.m_d1 > 0 else THESIS_M_D)
    base = dataclasses.replace(plant, m_d1=0.0, m_d2=0.0)
    start = dict(two_dg_start(sc), theta_diff0=float(theta_diff0))
    p = sc.sync.params
    gains = dict(k_ps=p.k_ps, k_is=p.k_is, angle_unit=p.angle_unit, clip_pu=p.clip_pu)
    for label, m in (("without_m_d", 0.0), ("with_m_d", m_with)):
        pm = dataclasses.replace(base, m_d1=m, m_d2=m)
        w_c, ph = margins(pm, p.k_ps, p.k_is)
        ts, pk = two_dg_metrics(pm, p.k_ps, p.k_is, dt=dt, clip_pu=p.clip_pu, **start)
        gains[label] = dict(m_d=m, omega_c=w_c, phase_margin_deg=math.degrees(ph), sync_time_s=_finite(ts), peak_w=pk)
    out = dict(
        scenario=sc.name,
        pair=dict(
            pair,
            k12_w_per_rad=plant.k12,
            m_p=plant.m_p1,
            m_d_with=m_with,
            c_f=plant.c_f,
            t_d_s=plant.t_d,
            angle_unit=plant.angle_unit,
        ),
        start=dict(
            f_mg_hz=start["omega_star0"] / (2 * math.pi),
            f_g_hz=start["omega_g"] / (2 * math.pi),
            theta_diff0_deg=math.degrees(theta_diff0),
        ),
        gains=gains,
        fig4_5_phase_margin=phase_margin_sweep(base, omega_0s, phi_m_degs, (0.0, m_with), start, dt),
        fig4_5_delay=delay_sweep_two_dg(base, delays_s, delay_omega_0s, delay_phi_m_deg, (0.0, m_with), start, dt),
        fig4_6_m_d=md_sweep_two_dg(base, p.k_ps, p.k_is, m_d_values, start, dt),
        thesis=THESIS,
    )
    if plots is not None:
        _plot_sweeps(out, Path(plots))
    return out


def format_sync_sweeps(out: dict) -> str:
    """:func:`sync_sweeps` for the terminal: the scenario's gains, then a table per figure."""
    lines = [f"{out['scenario']}: two-DG re-synchronisation (reduced model, Figs. 4.5 and 4.6)"]
    g = out["gains"]
    lines.append(f"the scenario's sync PI: k_ps = {g['k_ps']:.4g}, k_is = {g['k_is']:.4g}")
    lines += table(
        ["m_D [rad/W]", "crossover [rad/s]", "phase margin [deg]", "sync time [s]", "peak P_12 [W]"],
        [
            [
                f"{r['m_d']:.3g}",
                num(r["omega_c"], ".4g"),
                num(r["phase_margin_deg"], ".1f"),
                num(r["sync_time_s"], ".2f"),
                num(r["peak_w"], ".0f"),
            ]
            for r in (g["without_m_d"], g["with_m_d"])
        ],
    )
    design = [
        "m_D [rad/W]",
        "T_d [ms]",
        "phase margin [deg]",
        "omega_0 [rad/s]",
        "k_ps",
        "k_is",
        "sync time [s]",
        "peak P_12 [W]",
    ]
    for key, title in (
        ("fig4_5_phase_margin", "Fig. 4.5a-d: the PI designed for a crossover omega_0 and a phase margin"),
        ("fig4_5_delay", "Fig. 4.5e-f: the PI designed anew for each delay T_d"),
    ):
        lines.append(f"{title} (-: no PI meets it, or it never synchronised):")
        lines += table(
            design,
            [
                [
                    f"{r['m_d']:.3g}",
                    f"{r['t_d_s'] * 1e3:g}",
                    f"{r['phi_m_deg']:g}",
                    f"{r['omega_0']:g}",
                    num(r["k_ps"], ".4g"),
                    num(r["k_is"], ".4g"),
                    num(r["sync_time_s"], ".2f"),
                    num(r["peak_w"], ".0f"),
                ]
                for r in out[key]
            ],
        )
    lines.append("Fig. 4.6: the scenario's PI against m_D:")
    lines += table(
        ["m_D [rad/W]", "sync time [s]", "peak P_12 [W]"],
        [[f"{r['m_d']:.3g}", num(r["sync_time_s"], ".2f"), num(r["peak_w"], ".0f")] for r in out["fig4_6_m_d"]],
    )
    return "\n".join(lines)


def format_md_sweep(r: dict) -> str:
    """:func:`md_sweep` for the terminal."""
    lim = r["limit_m_d"]
    head = f"{r['scenario']}: closed loop with the sync PI of {r['leader']} (Fig. 4.7); stability limit in m_D: " + (
        "none in the sweep" if lim is None else f"{lim:.3g} rad/W"
    )
    rows = [
        [f"{row['m_d']:.3g}", f"{row['max_re']:+.4f}", "stable" if row["stable"] else "UNSTABLE"] for row in r["sweep"]
    ]
    return "\n".join([head, *table(["m_D [rad/W]", "max Re [1/s]", "stability"], rows)])


# ----------------------------------------------------------------------------------------------
# The linearised microgrid with the synchronisation loop (Section 4.5.2, Fig. 4.7)


def synchronised_system(system):
    """(system, power flow) at the end of the synchronisation: contactor open, the grid at 1 pu,
    the island at 1 pu. A droop-only island's set points omega*_i are raised together until its
    power flow runs at 1 pu (the sync PI has raised the leader's, the consensus the followers');
    a sharing island runs at 1 pu already."""
    grid = dataclasses.replace(system.grid, closed=np.zeros(system.grid.n, bool), f_pu=np.ones(system.grid.n))
    s = dataclasses.replace(system, grid=grid, frame="fixed")
    droop = np.array([r == "droop" for r in s.gfr.pf])
    g = s.gfr
    for _ in range(10):
        pf = powerflow.solve(dataclasses.replace(s, gfr=g))
        if abs(pf.omega - 1.0) < 1e-13:
            return dataclasses.replace(s, gfr=g), pf
        if not droop.any():
            break
        g = dataclasses.replace(g, omega_star=np.where(droop, g.omega_star + (1.0 - pf.omega), g.omega_star))
    raise InputError(f"{system.name}: no islanded operating point at 1 pu (power-flow frequency {pf.omega:.6g} pu)")


class SyncLinear:
    """Builds the closed-loop linear model of a scenario with the sync leader's PI, for any m_D.

    ``build(m_d)`` -> (LinearModel, Model): m_D [rad/W] on every converter (None: the scenario's).
    ``delay_s``: every link's delay (None: the scenario's links, each at its mean delay);
    ``pcc_delay_s``: the PCC measurement's link to the leader (None: [sync] pcc_delay_s)."""

    def __init__(self, scenario, delay_s: float | None = None, pcc_delay_s: float | None = None, order: int = 3):
        sc = _load(scenario)
        self.sc, self.order = sc, order
        self.swarm = dataclasses.replace(sc.needs_swarm(), links=mean_delay_links(sc.needs_swarm().links))
        self.delay_s = delay_s
        self.pcc_delay_s = float(sc.sync.pcc_delay_s if pcc_delay_s is None else pcc_delay_s)
        self.system, self.pf = synchronised_system(sc.needs_system())
        self.leader = sc.sync.leader
        g, b = self.system.gfr, self.system.bases
        k = list(g.names).index(self.leader)
        self.gains = sync_gains(sc.sync.params, b.omega_b, b.s_va, float(g.m_p[k]))
        self.law = sync_pi_state_space(self.gains)  # (4.10), read off the law

    def build(self, m_d: float | None = None, sync: bool = True) -> tuple[LinearModel, Model]:
        """(closed loop, plant model) at m_D = ``m_d`` [rad/W]; ``sync`` False leaves the leader's
        consensus row (its set point held, or pinned) instead of the sync PI."""
        system = self.system
        if m_d is not None:
            gfr = dataclasses.replace(system.gfr, m_d=np.full(system.gfr.n, float(m_d) * system.bases.s_va))
            system = dataclasses.replace(system, gfr=gfr)
        model = Model(system, self.pf)
        x0 = model.initial_state()
        names = list(model.grid.names)
        grid = self.sc.sync.params.breaker if self.sc.sync.params.breaker in names else names[0]
        A, B, C, D, u_names, y_names = linearize(model, 0.0, x0, inputs=(), outputs=LAW_OUTPUTS + ("grid.theta_pcc",))
        lin = closed_loop(
            A,
            C,
            model.state_names(),
            y_names,
            self.swarm,
            system.gfr.m_p,
            system.gfr.n_q,
            delay_s=self.delay_s,
            order=self.order,
            B=B,
            D=D,
            input_names=u_names,
        )
        if not sync:
            return lin, model
        # theta_diff = theta_g - theta_pcc; in the fixed frame with the grid at 1 pu theta_g is constant
        row = np.zeros(lin.A.shape[0])
        row[: A.shape[0]] = -C[y_names.index(f"{grid}/theta_pcc")]
        lin = drive_setpoint(
            lin, f"{self.leader}/w*", self.law, row, delay_s=self.pcc_delay_s, order=self.order, label="theta_diff"
        )
        return lin, model


def _angle_deg(lam: complex) -> float:
    """The Fig. 4.7 angle of an eigenvalue: of the member with Im >= 0, in [0, 180] deg."""
    return math.degrees(math.atan2(abs(lam.imag), lam.real))


def _mode_info(lam: complex) -> dict:
    mag = abs(lam)
    return dict(
        re=float(lam.real),
        im=float(abs(lam.imag)),
        modulus=float(mag),
        angle_deg=_angle_deg(lam),
        freq_hz=float(abs(lam.imag) / (2 * math.pi)),
        damping=float(-lam.real / mag) if mag > 0 else 1.0,
    )


def _element_shares(P_col: np.ndarray, names: list[str], kinds: dict) -> dict:
    acc: dict = {}
    for name, p in zip(names, P_col):
        el = element_of(name, kinds)
        acc[el] = acc.get(el, 0.0) + float(p)
    return dict(sorted(acc.items(), key=lambda kv: -kv[1]))


def md_sweep(  # noqa: C901
    scenario,
    m_d_values,
    delay_s: float | None = None,
    *,
    pcc_delay_s: float | None = None,
    reference_m_d: float | None = None,
    tol: float = 1e-3,
    moved: float = 0.1,
    order: int = 3,
    plots: Path | None = None,
) -> dict:
    """Eigenvalues of the linearised microgrid with the consensus secondary, the leader's sync PI
    (4.10) on theta_diff and Pade delays, over the derivative droop m_D [rad/W] (Fig. 4.7), as a
    JSON-able dict.

    ``delay_s``: every link's delay [s] (None: the scenario's, at their means); ``pcc_delay_s``: the
    PCC measurement's link (None: [sync] pcc_delay_s, 0 in the thesis's cases);
    ``reference_m_d``: where the modes are described (default: the scenario's [gfr] m_d, or 5.33e-5
    if it has none); it is added to the sweep. Keys:

    * "sweep": per m_D the largest real part of the non-structural eigenvalues and whether stable;
    * "limit_m_d": the smallest m_D at which an eigenvalue crosses into Re > 0 (first unstable point
      of the sweep, refined by bisection to the relative ``tol``; null if the sweep stays stable),
      with "limit_mode" (the crossing eigenvalue and its dominant states) and "first_unstable_m_d";
    * "groups": the modes that m_D moves (a distance above ``moved`` in Fig. 4.7's coordinates,
      log10 |lambda| and angle / 45 deg, between the first and any later m_D), grouped by kind
      (real, complex), the element that dominates their participation at the reference m_D and
      whether |lambda| grows with m_D: members, the representative (the least damped complex member,
      the slowest real one) with its track over the sweep, and the thesis's label we identify it
      with (our identification from the thesis's description of <1>-<4>);
    * "reference": the eigenvalues at the reference m_D, the least-damped non-structural modes first;
      "sync_mode": the mode in which the leader's set point omega*_1 participates most (the
      synchronisation loop's own);
    * "operating_point", "delays", "thesis".

    With ``plots`` a folder: fig4_7.png (angle against log |lambda|, coloured by m_D)."""
    lin_builder = SyncLinear(scenario, delay_s=delay_s, pcc_delay_s=pcc_delay_s, order=order)
    sc, system = lin_builder.sc, lin_builder.system
    b = system.bases
    if reference_m_d is None:
        m0 = float(sc.needs_system().gfr.m_d[0]) / b.s_va
        reference_m_d = m0 if m0 > 0 else THESIS_M_D
    values = sorted({float(v) for v in m_d_values} | {float(reference_m_d)})
    if any(v < 0 for v in values):
        raise InputError("m_D must be >= 0 rad/W")
    cache: dict = {}

    def A_of(v: float) -> np.ndarray:
        if v not in cache:
            cache[v] = lin_builder.build(v)[0].A
        return cache[v]

    sweep = []
    with Progress("m_D sweep", len(values), "values") as bar:
        for v in values:
            sweep.append(dict(m_d=v, max_re=max_real(A_of(v))))
            bar.advance()
    for row in sweep:
        row["stable"] = bool(row["max_re"] < 0)
    # Stability limit: the first unstable point of the sweep, then bisection (as critical_delay).
    limit = first_bad = None
    for k, row in enumerate(sweep):
        if not row["stable"]:
            first_bad = row["m_d"]
            lo, hi = (sweep[k - 1]["m_d"] if k else 0.0), row["m_d"]
            if k == 0 and max_real(A_of(0.0)) >= 0:
                lo = hi = 0.0
            while hi - lo > tol * hi:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if max_real(lin_builder.build(mid)[0].A) < 0 else (lo, mid)
            limit = hi
            break
    # The modes at the reference m_D, with participation on the KCL-consistent subspace.
    lin_ref, model = lin_builder.build(reference_m_d)
    kinds = {name: kind for name, kind in zip(model.br.name, model.br.kind)}
    kinds.update({n: blk.kind for blk in model.blocks for n in blk.names})
    N = kcl_basis(model, lin_ref.A.shape[0])
    md = restricted_modes(lin_ref.A, N, lin_ref.state_names)
    keep = ~structural(md.lam)

    def describe(lam: complex, k_dom: int = 4) -> dict:
        i = int(np.argmin(np.abs(md.lam - lam)))
        return dict(
            _mode_info(md.lam[i]),
            dominant_states=[s for s, _ in md.dominant_states(i, k_dom)],
            elements=_element_shares(md.P[:, i], md.names, kinds),
        )

    w_row = md.names.index(f"{lin_builder.leader}/w*")
    i_sync = int(np.flatnonzero(keep)[np.argmax(md.P[w_row, keep])])
    sync_mode = describe(complex(md.lam[i_sync].real, abs(md.lam[i_sync].imag)))
    ref_modes = sorted((lam for lam in md.lam[keep] if lam.imag >= 0), key=lambda lam: -lam.real / abs(lam))
    reference = dict(m_d=reference_m_d, modes=[describe(lam) for lam in ref_modes[:12]])
    limit_mode = None
    if limit is not None:
        lin_lim, mod_lim = lin_builder.build(limit)
        Nl = kcl_basis(mod_lim, lin_lim.A.shape[0])
        ml = restricted_modes(lin_lim.A, Nl, lin_lim.state_names)
        kl = ~structural(ml.lam)
        i = int(np.flatnonzero(kl)[np.argmax(ml.lam[kl].real)])
        limit_mode = dict(_mode_info(ml.lam[i]), dominant_states=[s for s, _ in ml.dominant_states(i, 4)])
    # Tracks over the sweep and the groups m_D moves.
    tracks = root_locus(A_of, values)
    r = values.index(reference_m_d)
    groups: dict = {}
    for col in range(tracks.shape[1]):
        tr = tracks[:, col]
        if np.any(structural(tr)) or tr[r].imag < -1e-9 * abs(tr[r]):
            continue  # structural, or the lower member of a complex pair
        lg = np.log10(np.abs(tr))
        ang = np.array([_angle_deg(x) for x in tr])
        dist = np.sqrt((lg - lg[0]) ** 2 + ((ang - ang[0]) / 45.0) ** 2)
        if dist.max() <= moved:
            continue
        kind = "complex" if abs(tr[r].imag) > 1e-6 * abs(tr[r]) else "real"
        info = describe(tr[r])
        element = next(iter(info["elements"]))
        trend = "grows" if abs(tr[-1]) > abs(tr[0]) else "falls"
        g = groups.setdefault(
            (kind, element, trend), dict(kind=kind, element=element, modulus_with_m_d=trend, members=[])
        )
        g["members"].append((tr, info))
    out_groups = []
    for g in groups.values():
        if g["kind"] == "complex":
            tr, info = min(g["members"], key=lambda m: m[1]["damping"])
        else:
            tr, info = min(g["members"], key=lambda m: m[1]["modulus"])
        out_groups.append(
            dict(
                kind=g["kind"],
                element=g["element"],
                modulus_with_m_d=g["modulus_with_m_d"],
                members=len(g["members"]),
                reference=info,
                track=[dict(m_d=v, **_mode_info(x)) for v, x in zip(values, tr)],
                thesis_label=None,
            )
        )
    _label_groups(out_groups)
    out = dict(
        scenario=sc.name,
        leader=lin_builder.leader,
        operating_point=dict(
            frame="fixed",
            breaker="open",
            f_pu=float(lin_builder.pf.omega),
            p_kw={n: float(p) * b.s_va / 1e3 for n, p in zip(system.gfr.names, lin_builder.pf.gfr_p)},
            states=int(lin_ref.A.shape[0]),
            kcl_invariants=int(lin_ref.A.shape[0] - N.shape[1]),
            structural_zeros=int(np.sum(structural(np.linalg.eigvals(lin_ref.A)))),
        ),
        delays=dict(
            link_delay_s=delay_s,
            link_delays_s={
                f"{s}->{d}": lin_builder.swarm.links.params(s, d).delay_s for s, d, _ in lin_builder.swarm.graph.edges
            }
            if delay_s is None
            else None,
            pcc_delay_s=lin_builder.pcc_delay_s,
            pade_order=order,
        ),
        sync_pi=dict(k_ps_pu_per_rad=lin_builder.gains.k_ps, k_is_pu_per_rad_s=lin_builder.gains.k_is),
        m_d_values=values,
        sweep=sweep,
        limit_m_d=limit,
        first_unstable_m_d=first_bad,
        limit_mode=limit_mode,
        groups=out_groups,
        reference=reference,
        sync_mode=sync_mode,
        thesis=THESIS,
    )
    if plots is not None:
        _plot_md(values, [np.linalg.eigvals(A_of(v)) for v in values], out_groups, Path(plots))
    return out


def _label_groups(groups: list) -> None:
    """Our identification with the thesis's <1>-<4> (Section 4.5.2): <1> real, its modulus falling
    with m_D (the integral of the frequency); <2> real, its modulus growing (the measurement filter);
    <3>, <4> the two complex groups of a converter's own states that m_D moves most, in order of
    modulus. Other groups keep no label."""
    real_fall = sorted(
        (g for g in groups if g["kind"] == "real" and g["modulus_with_m_d"] == "falls"),
        key=lambda g: g["reference"]["modulus"],
    )
    real_grow = sorted(
        (g for g in groups if g["kind"] == "real" and g["modulus_with_m_d"] == "grows"),
        key=lambda g: g["reference"]["modulus"],
    )
    if real_fall:
        real_fall[0]["thesis_label"] = "<1>"
    if real_grow:
        real_grow[0]["thesis_label"] = "<2>"

    def movement(g):
        lg = [math.log10(t["modulus"]) for t in g["track"]]
        ang = [t["angle_deg"] for t in g["track"]]
        return max(math.hypot(a - lg[0], (b - ang[0]) / 45.0) for a, b in zip(lg, ang))

    inner = set(GROUPS.values())  # a converter's own states (loads, lines, delays excluded)
    cx = sorted((g for g in groups if g["kind"] == "complex" and g["element"] in inner), key=movement, reverse=True)[:2]
    for label, g in zip(("<3>", "<4>"), sorted(cx, key=lambda g: g["reference"]["modulus"])):
        g["thesis_label"] = label


# ----------------------------------------------------------------------------------------------
# Plots (matplotlib Agg)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_sweeps(out: dict, folder: Path) -> None:
    plt = _plt()
    folder.mkdir(parents=True, exist_ok=True)
    m_with = out["pair"]["m_d_with"]
    rows = out["fig4_5_phase_margin"]
    fig, ax = plt.subplots(2, 2, figsize=(11, 8), sharex=True)
    for c, m in enumerate((0.0, m_with)):
        for ph in sorted({r["phi_m_deg"] for r in rows}):
            sel = [r for r in rows if r["m_d"] == m and r["phi_m_deg"] == ph and r["feasible"]]
            w = [r["omega_0"] for r in sel]
            ax[0, c].plot(
                w,
                [r["sync_time_s"] if r["sync_time_s"] is not None else np.nan for r in sel],
                "o-",
                label=f"phi_m = {ph:g} deg",
            )
            ax[1, c].plot(w, [r["peak_w"] / 1e3 for r in sel], "o-", label=f"phi_m = {ph:g} deg")
        ax[0, c].set(title=f"m_D = {m:g} rad/W", ylabel="sync time [s]")
        ax[1, c].set(xlabel="omega_0 [rad/s]", ylabel="peak |P_12| [kW]")
        ax[0, c].legend(fontsize=8)
    fig.suptitle(f"Fig. 4.5a-d (two-DG model, T_d = {out['pair']['t_d_s'] * 1e3:g} ms)")
    fig.tight_layout()
    fig.savefig(folder / "fig4_5.png", dpi=110)
    plt.close(fig)
    rows = out["fig4_5_delay"]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    for c, m in enumerate((0.0, m_with)):
        for w in sorted({r["omega_0"] for r in rows}):
            sel = [r for r in rows if r["m_d"] == m and r["omega_0"] == w and r["feasible"]]
            ax[c].plot(
                [r["t_d_s"] * 1e3 for r in sel], [r["peak_w"] / 1e3 for r in sel], "o-", label=f"omega_0 = {w:g} rad/s"
            )
        ax[c].set(title=f"m_D = {m:g} rad/W", xlabel="T_d [ms]", ylabel="peak |P_12| [kW]")
        ax[c].legend(fontsize=8)
    fig.suptitle("Fig. 4.5e-f (phi_m = 60 deg)")
    fig.tight_layout()
    fig.savefig(folder / "fig4_5_delay.png", dpi=110)
    plt.close(fig)
    rows = out["fig4_6_m_d"]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    m = [r["m_d"] for r in rows]
    ax.plot(m, [r["peak_w"] / 1e3 for r in rows], "b--o", label="peak |P_12| (simplified)")
    ax.set(xlabel="m_D [rad/W]", ylabel="peak [kW]", title="Fig. 4.6 (simplified two-DG model)")
    ax2 = ax.twinx()
    ax2.plot(m, [r["sync_time_s"] if r["sync_time_s"] is not None else np.nan for r in rows], "k--s", label="sync time")
    ax2.set(ylabel="sync time [s]")
    fig.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "fig4_6.png", dpi=110)
    plt.close(fig)


def _plot_md(values, lams, groups, folder: Path) -> None:
    plt = _plt()
    folder.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 5.5))
    sc = None
    for v, lam in zip(values, lams):
        ph, mag, _ = phase_magnitude(lam[~structural(lam)])
        sc = ax.scatter(mag, ph, s=6, c=np.full(ph.size, v), vmin=values[0], vmax=values[-1], cmap="viridis")
    for g in groups:
        if g["thesis_label"]:
            ref = g["reference"]
            ax.annotate(g["thesis_label"], (ref["modulus"], ref["angle_deg"]), fontsize=10, color="r")
    ax.set_xscale("log")
    ax.axhline(90, color="r", lw=0.8)
    ax.set(xlabel="|lambda| [rad/s]", ylabel="angle [deg]", title="Fig. 4.7: eigenvalues over m_D", ylim=(80, 182))
    if sc is not None:
        fig.colorbar(sc, label="m_D [rad/W]")
    fig.tight_layout()
    fig.savefig(folder / "fig4_7.png", dpi=110)
    plt.close(fig)
