"""The report of a sweep (``sitl.sweep``): one table, a pooled summary per grid point, curves
with bands, the failures.

Every figure is one the runs themselves report (``sitl.connectivity.metrics`` and
``seed_figures`` per seed, the rates runs' metrics rows and report), pooled over the seeds of
a grid point: the mean and the 95% interval of the mean (Student's t over the seeds; none for
a single seed).  The ratio to the oracle is that of the pooled means (as bench/agent.py
reports it); its per-seed spread is beside it.  Rates runs have no oracle, and report no link
gains or lengths: those columns stay empty for them.

Files: ``table.csv`` (one row per run and period), ``summary.csv`` and ``summary.json`` (one
row per grid point, at the last period, and at the sweep's ``at_periods`` as ``name@k``),
``curves.csv`` (pooled per point and period), ``sweep_cost.png`` and ``sweep_min_gain.png``
or ``sweep_delivered.png`` (one line per grid point, its band the 95% interval),
``failures.json``.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: per-period figures of a connectivity run, for SPSA and the oracle (``metrics``)
CONN_METRICS = ("cost", "windowed_cost", "min_gain_db", "mean_gain_db", "mean_link_m")


def interval(values: list[float] | np.ndarray) -> tuple[float, float, float]:
    """Mean and 95% interval of the mean (t over the values); NaN bounds below two values."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if len(v) == 0:
        return math.nan, math.nan, math.nan
    m = float(v.mean())
    if len(v) < 2:
        return m, math.nan, math.nan
    from scipy.stats import t

    h = float(t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))
    return m, m - h, m + h


def _curves(rec: dict[str, Any], experiment: str) -> dict[str, np.ndarray]:
    """A run's per-period curves, by column name."""
    r = rec["result"]
    if experiment == "connectivity":
        c = {f"{who}_{m}": np.asarray(r[who][m], dtype=float)
             for who in ("spsa", "oracle") for m in CONN_METRICS}
        c["cost_ratio"] = c["spsa_windowed_cost"] / c["oracle_windowed_cost"]
    else:
        rows = r["rows"]
        c = {k: np.asarray([np.nan if row.get(k) is None else float(row[k]) for row in rows])
             for k in ("cost", "windowed_cost", "demanded", "delivered")}
        c["floodmin_complete_share"] = np.asarray(
            [row["floodmin_complete"] / max(1, row["agents_in_period"]) for row in rows])
    k = len(next(iter(c.values())))
    c["flight_min"] = (np.arange(k) + 1) * r["period_s"] / 60.0
    return c


def table_rows(sweep: Any, runs: list[Any], records: list[dict[str, Any] | None]
               ) -> list[dict[str, Any]]:
    """One row per successful run and period: the point, the seed, the run's figures."""
    rows = []
    for run, rec in zip(runs, records, strict=True):
        if rec is None or not rec["ok"]:
            continue
        curves = _curves(rec, sweep.experiment)
        if sweep.experiment == "rates":
            extra = {k: v for k, v in rec["result"]["rows"][0].items()
                     if k.startswith("delivered_")}
            per_source = {k: [row.get(k) for row in rec["result"]["rows"]] for k in extra}
        for k in range(len(curves["flight_min"])):
            row: dict[str, Any] = {"point": run.point.index, "label": run.point.label(),
                                   "scenario": run.point.scenario,
                                   **{g: json.dumps(v) if isinstance(v, dict | list) else v
                                      for g, v in run.point.values.items()},
                                   "seed": run.spec.seed, "key": run.key, "period": k}
            row.update({name: _num(v[k]) for name, v in curves.items()})
            if sweep.experiment == "rates":
                row.update({name: v[k] for name, v in per_source.items()})
            row["run_floodmin_complete"] = _num(rec["result"]["floodmin_complete"])
            rows.append(row)
    return rows


def _num(v: Any) -> float | None:
    f = float(v)
    return round(f, 6) if math.isfinite(f) else None


def point_summary(sweep: Any, point: Any, recs: list[dict[str, Any]], failed: int
                  ) -> dict[str, Any]:
    """The pooled figures of one grid point (at its last period)."""
    out: dict[str, Any] = {"point": point.index, "label": point.label(),
                           "scenario": point.scenario, **point.values, "runs": len(recs),
                           "failed": failed, "seeds": [r["seed"] for r in recs]}
    if not recs:
        return out
    res = [r["result"] for r in recs]
    curves = [_curves(r, sweep.experiment) for r in recs]
    last = {name: [c[name][-1] for c in curves] for name in curves[0]}
    out["periods"] = len(curves[0]["flight_min"])
    out["flight_min"] = float(np.mean(last["flight_min"]))
    out["floodmin_complete"] = float(np.mean([r["floodmin_complete"] for r in res]))
    out["run_s_summed"] = float(sum(r["wall_s"] for r in res))
    wc = "spsa_windowed_cost" if sweep.experiment == "connectivity" else "windowed_cost"
    out["windowed_cost"], out["windowed_cost_ci95_lo"], out["windowed_cost_ci95_hi"] = \
        interval(last[wc])
    if sweep.experiment == "connectivity":
        out["oracle_windowed_cost"] = float(np.mean(last["oracle_windowed_cost"]))
        out["cost_ratio"] = out["windowed_cost"] / out["oracle_windowed_cost"]
        _, out["cost_ratio_ci95_lo"], out["cost_ratio_ci95_hi"] = interval(last["cost_ratio"])
        out["min_gain_db"], out["min_gain_db_ci95_lo"], out["min_gain_db_ci95_hi"] = \
            interval(last["spsa_min_gain_db"])
        out["oracle_min_gain_db"] = float(np.nanmean(last["oracle_min_gain_db"]))
        # the lowest per-period minimum gain after the transient, worst seed (seed_figures)
        out["min_gain_lowest_db"] = min(r["figures"]["spsa"]["min_gain_lowest_db"] for r in res)
        out["mean_link_m"], out["mean_link_m_ci95_lo"], out["mean_link_m_ci95_hi"] = \
            interval(last["spsa_mean_link_m"])
        out["oracle_mean_link_m"] = float(np.nanmean(last["oracle_mean_link_m"]))
        out["seeds_meeting_goals"] = sum(bool(r["figures"]["goals_ok"]) for r in res)
    else:
        out["delivered_ratio"], out["delivered_ratio_ci95_lo"], \
            out["delivered_ratio_ci95_hi"] = interval([r["delivered"]["ratio"] for r in res])
    for k in getattr(sweep, "at_periods", []):
        if k > out["periods"]:
            continue
        at = {name: [c[name][k - 1] for c in curves] for name in curves[0]}
        m, lo, hi = interval(at[wc])
        out.update({f"windowed_cost@{k}": m, f"windowed_cost_ci95_lo@{k}": lo,
                    f"windowed_cost_ci95_hi@{k}": hi})
        if sweep.experiment == "connectivity":
            out[f"cost_ratio@{k}"] = m / float(np.mean(at["oracle_windowed_cost"]))
            out[f"min_gain_db@{k}"] = float(np.nanmean(at["spsa_min_gain_db"]))
            out[f"oracle_min_gain_db@{k}"] = float(np.nanmean(at["oracle_min_gain_db"]))
            out[f"mean_link_m@{k}"] = float(np.nanmean(at["spsa_mean_link_m"]))
            out[f"oracle_mean_link_m@{k}"] = float(np.nanmean(at["oracle_mean_link_m"]))
    return out


def pooled_curves(sweep: Any, point: Any, recs: list[dict[str, Any]]
                  ) -> dict[str, list[tuple[float, float, float]]]:
    """Per period: (mean, lo, hi) of each curve over the point's seeds."""
    curves = [_curves(r, sweep.experiment) for r in recs]
    k = min(len(c["flight_min"]) for c in curves)
    return {name: [interval([c[name][i] for c in curves]) for i in range(k)]
            for name in curves[0]}


@dataclass
class SweepReport:
    """The written report: the summary rows, failures and files."""

    out: Path
    experiment: str
    summary: list[dict[str, Any]]
    failures: list[dict[str, Any]]
    files: list[str]

    def text(self) -> str:
        """What ``mavswarm sweep`` prints."""
        lines = []
        for s in self.summary:
            head = f"  {s['label']}: {s['runs']} runs" + \
                (f", {s['failed']} failed" if s["failed"] else "")
            if not s["runs"]:
                lines.append(head)
                continue
            cost = f"windowed cost {s['windowed_cost']:.1f}" + _ci(s, "windowed_cost")
            if self.experiment == "connectivity":
                lines.append(
                    f"{head}; at period {s['periods'] - 1}: {cost}, SPSA/oracle "
                    f"{s['cost_ratio']:.3f}" + _ci(s, "cost_ratio", 3)
                    + f"; min gain {s['min_gain_db']:.1f} dB (lowest after the transient "
                    f"{s['min_gain_lowest_db']:.1f}); mean link {s['mean_link_m']:.0f} m; "
                    f"flight {s['flight_min']:.1f} min; Floodmin "
                    f"{100 * s['floodmin_complete']:.1f}%")
            else:
                lines.append(
                    f"{head}; at period {s['periods'] - 1}: {cost}; delivered "
                    f"{100 * s['delivered_ratio']:.1f}% of the demand; flight "
                    f"{s['flight_min']:.1f} min; Floodmin {100 * s['floodmin_complete']:.1f}%")
        for f in self.failures:
            lines.append(f"  FAILED {f['label']} seed {f['seed']}: {f['error']} "
                         f"(runs/{f['key']}.json)")
        lines.append(f"  outputs in {self.out}/: " + ", ".join(self.files))
        return "\n".join(lines)


def _ci(s: dict[str, Any], name: str, digits: int = 1) -> str:
    lo, hi = s.get(f"{name}_ci95_lo"), s.get(f"{name}_ci95_hi")
    if lo is None or not math.isfinite(lo):
        return ""
    return f" [{lo:.{digits}f}, {hi:.{digits}f}]"


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields or ["point"])
        w.writeheader()
        for r in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, dict | list) else v
                        for k, v in r.items()})


def write_report(out: Path, sweep: Any, runs: list[Any],
                 records: list[dict[str, Any] | None]) -> SweepReport:
    """Write every file of the report from the stored records."""
    files = ["sweep.json", "runs/"]
    _write_csv(out / "table.csv", table_rows(sweep, runs, records))
    files.append("table.csv")
    summary, curves = [], {}
    for p in sweep.points():
        mine = [rec for run, rec in zip(runs, records, strict=True)
                if run.point.index == p.index and rec is not None]
        ok = [r for r in mine if r["ok"]]
        summary.append(point_summary(sweep, p, ok, len(mine) - len(ok)))
        if ok:
            curves[p.index] = pooled_curves(sweep, p, ok)
    _write_csv(out / "summary.csv", summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    rows = []
    for i, cs in curves.items():
        for k in range(len(cs["flight_min"])):
            row: dict[str, Any] = {"point": i, "period": k}
            for name, v in cs.items():
                m, lo, hi = v[k]
                row.update({name: _num(m), f"{name}_ci95_lo": _num(lo),
                            f"{name}_ci95_hi": _num(hi)})
            rows.append(row)
    _write_csv(out / "curves.csv", rows)
    failures = [{"key": rec["key"], "label": rec["label"], "seed": rec["seed"],
                 "error": rec["error"], "traceback": rec["traceback"],
                 "worker": rec["worker"]}
                for rec in records if rec is not None and not rec["ok"]]
    (out / "failures.json").write_text(json.dumps(failures, indent=1))
    files += ["summary.csv", "summary.json", "curves.csv", "failures.json"]
    files += plots(out, sweep, curves)
    return SweepReport(out, sweep.experiment, summary, failures, files)


def plots(out: Path, sweep: Any, curves: dict[int, dict[str, Any]]) -> list[str]:
    """The pooled curves, one line per grid point with its 95% band."""
    if not curves:
        return []
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    labels = {p.index: p.label() for p in sweep.points()}
    if sweep.experiment == "connectivity":
        panels = [("sweep_cost.png", [("spsa_windowed_cost", "windowed service cost (SPSA)"),
                                      ("cost_ratio", "SPSA / oracle windowed cost")]),
                  ("sweep_min_gain.png", [("spsa_min_gain_db",
                                           "minimum true link gain (dB above noise)"),
                                          ("spsa_mean_link_m", "mean link length (m)")])]
    else:
        panels = [("sweep_cost.png", [("windowed_cost", "windowed service cost")]),
                  ("sweep_delivered.png", [("delivered", "delivered rate (units)"),
                                           ("floodmin_complete_share",
                                            "Floodmin complete (share of agents)")])]
    files = []
    for name, axes_spec in panels:
        fig, axes = plt.subplots(len(axes_spec), 1, figsize=(8, 3.2 * len(axes_spec)),
                                 sharex=True, squeeze=False)
        for ax, (col, ylabel) in zip(axes[:, 0], axes_spec, strict=True):
            for i, cs in curves.items():
                v = np.array([[np.nan if x is None else x for x in t] for t in cs[col]],
                             dtype=float)
                k = np.arange(len(v))
                line, = ax.plot(k, v[:, 0], label=labels[i])
                ax.fill_between(k, v[:, 1], v[:, 2], color=line.get_color(), alpha=0.2,
                                lw=0)
            if col == "cost_ratio":
                ax.axhline(1.0, color="k", lw=0.8)
            ax.set_ylabel(ylabel, fontsize=8)
        axes[-1, 0].set_xlabel("period")
        axes[0, 0].legend(fontsize=7)
        fig.suptitle(f"sweep {sweep.name}: pooled over seeds, bands 95% of the mean")
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        files.append(name)
    return files
