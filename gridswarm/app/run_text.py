"""What ``gridswarm run`` prints at the end of a run: how it went, then its study's own results
(re-synchronisation, black start, economic dispatch, or the secondary's steady state), each from
summary.json (gridswarm/app/summary.py), with Hz and kW beside pu; then the links, the processes,
the health verdict and the files."""

from __future__ import annotations

from gridswarm.app.tables import num, table
from gridswarm.scenario import Scenario


def format_run(res: dict, sc: Scenario) -> str:
    f_hz = sc.needs_system().bases.f_hz
    lines = [
        f"{res['scenario']} ({res['mode']}, seed {res['seed']}): {res['sim_s']:.2f} s simulated in "
        f"{res['wall_s']:.1f} s wall, {res['deadline_misses']} deadline misses, "
        f"{res['refused_setpoints']} set points refused; {res['ended_by']}, status {res['status']}"
    ]
    if "blackstart" in res:
        study = black_start_lines(res["blackstart"])
    elif "sync" in res:
        study = sync_lines(res["sync"]) + steady_lines(res, sharing=False)
    elif "dispatch" in res:
        study = dispatch_lines(res["dispatch"], f_hz) + steady_lines(res, sharing=False)
    else:
        study = steady_lines(res, sharing=True)
    lines += _aligned(study) + link_lines(res["links"])
    for name, r in res.get("roles", {}).items():
        if r["died_at_s"] is not None:
            lines.append(f"  {name} ended early at t = {r['died_at_s']:.3f} s (exit status {r['exit_code']})")
    lines.append(f"  health: {res['health']['verdict']}")
    lines += [f"    {why}" for why in res["health"]["reasons"]]
    if res["degraded"]:
        lines.append(f"  realtime lag: {'; '.join(res['degraded_why'])}")
    lines += [f"  wrote {f}" for f in res["files"]]
    return "\n".join(lines)


def _aligned(items: list[tuple[str, str] | str]) -> list[str]:
    """(label, value) items as ``label  value`` lines, the values aligned; a text item (a table's
    line) as it is."""
    width = max((len(it[0]) for it in items if isinstance(it, tuple)), default=0)
    return [f"  {it[0]:<{width}}  {it[1]}" if isinstance(it, tuple) else it for it in items]


def steady_lines(res: dict, sharing: bool) -> list:
    """The state at the end of the run; with ``sharing`` how far the converters are from the
    shares of the droop rules (m_P P and n_Q Q equal, Section 2.7)."""
    if res["freq_error_pu"] is None:
        return [("at the end", "no measurement came from the plant")]
    rows = [("frequency error at the end", f"{num(res['freq_error_hz'])} Hz ({num(res['freq_error_pu'])} pu)")]
    if sharing:
        rows += [
            (
                "P sharing error",
                f"{num(res['p_sharing_error_kw'])} kW off the droop share (m_P P spread "
                f"{num(res['p_sharing_error_pu'])} pu)",
            ),
            (
                "Q sharing error",
                f"{num(res['q_sharing_error_kvar'])} kvar off the droop share (n_Q Q spread "
                f"{num(res['q_sharing_error_pu'])} pu)",
            ),
        ]
    rows.append(("|v| spread", f"{num(res['v_spread_pu'], '.4f')} pu"))
    return rows


def sync_lines(s: dict) -> list:
    """The re-synchronisation (Chapter 4)."""
    if s["t_sync_start_s"] is None:
        began = "the leader never began to synchronise"
    else:
        began = f"the leader began to synchronise at {s['t_sync_start_s']:.2f} s"
    if s["t_close_s"] is None:
        closed = "the grid breaker did not close"
    else:
        closed = f"the grid breaker closed at {s['t_close_s']:.2f} s"
    rows = [
        ("re-synchronisation", f"{began}; {closed}"),
        ("sync time (|theta_diff| < 2 deg)", "-" if s["sync_time_s"] is None else f"{s['sync_time_s']:.2f} s"),
        (
            "peak P while synchronising",
            "-" if s["peak_p12_kw"] is None else f"{s['peak_p12_kw']:.3g} kW ({s['peak_p12_pu']:.3g} pu)",
        ),
    ]
    if s["close_dp_kw"] is not None:
        rows.append(
            (
                "steps within 1 s of the close",
                f"P {s['close_dp_kw']:.3g} kW ({s['close_dp_pu']:.3g} pu), Q {s['close_dq_kvar']:.3g} kvar "
                f"({s['close_dq_pu']:.3g} pu), frequency {s['close_df_hz']:.3g} Hz",
            )
        )
    rows.append(("close requests refused", str(s["refused_closes"])))
    return rows


def black_start_lines(b: dict) -> list:
    """The black start (Chapter 6): the outcome, then one row per stage."""
    done = f"completed at {b['t_complete_s']:.2f} s" if b["completed"] else "NOT completed"
    none = lambda xs: " ".join(xs) or "none"
    lines: list = [
        ("black start", f"{done} (DSO {b['dso_state'] or 'silent'})"),
        ("connection order", none(b["connection_order"])),
        ("not restored", none(b["not_restored"])),
        ("orphans", none(b["orphans"])),
        ("processes lost", none(b["processes_lost"])),
    ]
    rows = [
        [
            f"{s['t_s']:.2f}",
            s["action"],
            s.get("section", ""),
            num(s.get("section_load_kw"), ".1f") if "section" in s else "",
            num(s.get("sync_time_s"), ".2f") if "sync_time_s" in s else "",
            num(s.get("max_freq_hz"), ".3f") if "max_freq_hz" in s else "",
            num(s.get("close_peak_p_kw"), ".1f") if "close_peak_p_kw" in s else "",
            f"{s['p_served_kw']:.1f}",
            num(s["end"]["freq_error_hz"], ".1e"),
            num(s["end"]["p_spread_pct"], ".2f"),
        ]
        for s in b["stages"]
    ]
    headers = [
        "t [s]",
        "stage",
        "buses energised",
        "load [kW]",
        "sync [s]",
        "f max [Hz]",
        "close P [kW]",
        "P served [kW]",
        "f error [Hz]",
        "P spread [%]",
    ]
    lines += ["  stages (P served, f error and P spread: at the end of the stage, among the connected DGs):"]
    lines += table(headers, rows, indent="    ")
    by_type = ", ".join(f"{k} {n}" for k, n in b["messages_by_type"].items())
    return lines + [("messages by type", by_type or "none")]


def dispatch_lines(d: dict, f_hz: float) -> list:
    """The tertiary layer (Chapter 5): the last dispatch run, the cost against the optimum, how the
    hierarchy settles between changes, one row per dispatch run."""
    hz = lambda pu: "-" if pu is None else f"{pu * f_hz:.3g} Hz ({pu:.3g} pu)"
    pct = lambda x: "-" if x is None else f"{100 * x:+.3f} %"
    if d["status"] == "running":
        last = f"still running when the run ended ({d['iterations']} iterations, {d['messages']} messages)"
    else:
        last = (
            f"{d['status']} after {d['iterations']} iterations, {d['messages']} messages; e_bal "
            f"{num(d['e_bal_mw'], '+.3g')} MW (tolerance {d['balance_tolerance_mw']:.3g} MW)"
        )
    runs = f"{d['runs']} dispatch run" + ("s" if d["runs"] != 1 else "")
    rows = [("economic dispatch", f"{runs}; the last {last}")]
    if d["final_cost_per_h"] is not None:
        gap = (d["final_cost_per_h"] - d["optimal_cost_per_h"]) / d["optimal_cost_per_h"]
        rows.append(
            (
                "cost at the end",
                f"{d['final_cost_per_h']:.2f} $/h against the optimum {d['optimal_cost_per_h']:.2f} $/h ({pct(gap)})",
            )
        )
    if d["changes_checked"]:
        rows += [
            (
                "worst just before a change",
                f"frequency error {hz(d['worst_freq_error_before_change_pu'])} at "
                f"{num(d['worst_freq_error_before_s'], '.2f')} s; cost gap {pct(d['worst_cost_gap_before_change'])} "
                f"at {num(d['worst_cost_gap_before_s'], '.2f')} s",
            )
        ]
    if d["not_balanced"]:
        rows.append(("runs not balanced", ", ".join(map(str, d["not_balanced"]))))
    lines: list = rows
    if d["rounds"]:
        lines += ["  dispatch runs (f error, cost gap: just before the first change after the run is done):"]
        lines += table(
            ["run", "start [s]", "done [s]", "status", "e_bal [MW]", "f error [Hz]", "cost gap [%]"],
            [
                [
                    str(r["run"]),
                    f"{r['t_start_s']:.2f}",
                    num(r["t_done_s"], ".2f"),
                    r["status"],
                    num(r["e_bal_mw"], "+.2e"),
                    num(None if r["freq_error_at_check_pu"] is None else r["freq_error_at_check_pu"] * f_hz, ".2e"),
                    num(None if r["cost_gap"] is None else 100 * r["cost_gap"], "+.3f"),
                ]
                for r in d["rounds"]
            ],
            indent="    ",
        )
    return lines


def link_lines(links: list[dict]) -> list[str]:
    if not links:
        return []
    rows = [[f"{ln['src']}->{ln['dst']}", str(ln["sent"]), str(ln["delivered"]), str(ln["dropped"])] for ln in links]
    return table(["link", "sent", "delivered", "dropped"], rows)
