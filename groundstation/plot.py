"""A plan drawn like the paper's Fig. 3: links with width and label = flow rate."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never opens a window on the ground-station laptop
import matplotlib.pyplot as plt

from .planner import Plan


def plot_plan(plan: Plan, path: str | Path, title: str | None = None) -> None:
    """Write a PNG of ``plan``: planned positions, targets x_hat, per-link total flow rate."""
    pos = {nd.id: nd.position for nd in plan.nodes}
    rate: dict[tuple[int, int], float] = {}
    for f in plan.flows:
        for key, r in f.rates.items():
            rate[key] = rate.get(key, 0.0) + r
    r_max = max(rate.values(), default=1.0) or 1.0
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    for nd in plan.nodes:
        if not nd.fixed and nd.target != nd.position:
            ax.plot(*zip(nd.position, nd.target, strict=True), ":", color="0.6", lw=0.8)
            ax.plot(*nd.target, "x", color="0.5", ms=5)
    for (i, j), r in sorted(rate.items()):
        if r <= 1e-6 * r_max:
            continue
        (x0, y0), (x1, y1) = pos[i], pos[j]
        ax.annotate("", xy=(x1, y1), xytext=(x0, y0),
                    arrowprops={"arrowstyle": "-|>", "lw": 0.5 + 4.5 * r / r_max,
                                "color": "tab:blue", "shrinkA": 6, "shrinkB": 6})
        ax.text((x0 + x1) / 2, (y0 + y1) / 2, f"{r:.2f}", fontsize=8, color="tab:blue",
                ha="center", va="center",
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8})
    for nd in plan.nodes:
        ax.plot(*nd.position, "s" if nd.fixed else "o", color="k" if nd.fixed else "tab:red",
                ms=8 if nd.fixed else 6)
        ax.annotate(str(nd.id), nd.position, textcoords="offset points", xytext=(5, 5),
                    fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title or f"plan ({plan.channel.interference} interference, "
                          f"{'feasible' if plan.feasible else 'INFEASIBLE'})")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
