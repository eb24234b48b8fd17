"""What a sweep found: per scene, profile and plan, the probes each needs to reach the
raster's boundary error, over the seeds; and the plots.

The mark of a (scene, profile) is the median mean boundary error of its raster plan's
rows (over the raster's seeds). A plan *reaches* it at the smallest probe count from
which its mean error stays at or below the mark (``app.experiments.delineation.reach``), per seed;
the summary gives the median over the seeds and the worst seed (a seed that never
reaches it is the worst, and makes the median "not reached" when it is half or more).
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from app.experiments.delineation import reach


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else math.nan


def _variant(row: dict[str, Any]) -> tuple[str, int | None]:
    if row["n_spokes"] is not None:
        return ("n_spokes", row["n_spokes"])
    return ("budget", row["budget"])


def summarise(rows: list[dict[str, Any]], plan_order: list[str]) -> list[dict[str, Any]]:
    """One dict per (scene, profile) of ``rows`` (a sweep's table), its plans in
    ``plan_order``; see the module's docstring."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[(row["scene"], row["profile"])].append(row)
    out = []
    for (scene, profile), members in groups.items():
        good = [r for r in members if r["error"] is None]
        raster_rows = [r for r in good if r["plan_kind"] == "raster"]
        raster_label = raster_rows[0]["plan"] if raster_rows else None
        raster_rows = [r for r in raster_rows if r["plan"] == raster_label]
        mark = _median([r["mean_mm"] for r in raster_rows]) if raster_rows else None
        first = good[0] if good else members[0]
        group: dict[str, Any] = {
            "scene": scene,
            "profile": profile,
            "class_name": first["class_name"],
            "roi_area_mm2": first["roi_area_mm2"],
            "true_boundary_mm": first["true_boundary_mm"],
            "raster": None
            if mark is None
            else {
                "plan": raster_label,
                "probes": int(np.median([r["probes"] for r in raster_rows])),
                "mean_mm": round(mark, 4),
                "hausdorff_mm": round(_median([r["hausdorff_mm"] for r in raster_rows]), 4),
                "symmetric_difference_mm2": round(
                    _median([r["symmetric_difference_mm2"] for r in raster_rows]), 3
                ),
                "scan_s": round(_median([r["motion_s"] for r in raster_rows]), 1),
                "seeds": sorted({r["seed"] for r in raster_rows}),
            },
            "plans": [],
        }
        labels = [p for p in plan_order if any(r["plan"] == p for r in members)]
        for label in labels:
            group["plans"].append(
                _plan_summary(label, [r for r in members if r["plan"] == label], mark)
            )
        out.append(group)
    return out


def _plan_summary(label: str, rows: list[dict[str, Any]], mark: float | None) -> dict[str, Any]:
    failed = sorted({r["seed"] for r in rows if r["error"] is not None})
    good = [r for r in rows if r["error"] is None]
    seeds = sorted({r["seed"] for r in good})
    by_seed = {s: [r for r in good if r["seed"] == s] for s in seeds}
    reached = {s: (reach(by_seed[s], mark) if mark is not None else None) for s in seeds}
    summary: dict[str, Any] = {
        "plan": label,
        "kind": rows[0]["plan_kind"],
        "seeds": seeds,
        "failed_seeds": failed,
        "errors": sorted({r["error"] for r in rows if r["error"] is not None}),
        "reach_by_seed": {str(s): v for s, v in reached.items()},
        "reach_median": None,
        "reach_worst": None,
        "worst_seed": None,
    }
    if mark is not None and seeds:
        costs = [math.inf if reached[s] is None else float(reached[s]) for s in seeds]  # type: ignore[arg-type]
        median = float(np.median(costs))
        summary["reach_median"] = None if math.isinf(median) else int(median)
        worst_index = int(np.argmax(costs))
        summary["worst_seed"] = seeds[worst_index]
        worst = costs[worst_index]
        summary["reach_worst"] = None if math.isinf(worst) else int(worst)
    variants: dict[tuple[str, int | None], list[dict[str, Any]]] = defaultdict(list)
    for row in good:
        variants[_variant(row)].append(row)
    points = []
    for (key, value), members in sorted(variants.items(), key=lambda kv: _sort_key(kv[1])):
        point: dict[str, Any] = {
            key: value,
            "probes": int(np.median([r["probes"] for r in members])),
            "mean_mm": round(_median([r["mean_mm"] for r in members]), 4),
            "mean_mm_worst": round(max(r["mean_mm"] for r in members), 4),
            "hausdorff_mm": round(_median([r["hausdorff_mm"] for r in members]), 4),
            "symmetric_difference_mm2": round(
                _median([r["symmetric_difference_mm2"] for r in members]), 3
            ),
            "scan_s": round(_median([r["motion_s"] + (r["planner_s"] or 0.0) for r in members]), 1),
            "planner_s": round(_median([r["planner_s"] or 0.0 for r in members]), 2),
            "mean_mm_by_seed": {str(r["seed"]): r["mean_mm"] for r in members},
        }
        points.append(point)
    summary["points"] = points
    return summary


def _sort_key(rows: list[dict[str, Any]]) -> float:
    return float(np.median([r["probes"] for r in rows]))


def _reach_text(value: int | None, mark: float | None) -> str:
    if mark is None:
        return "no raster"
    return "not reached" if value is None else str(value)


def summary_text(groups: list[dict[str, Any]]) -> str:
    """The summary as a plain-text table (one line per scene, profile and plan)."""
    header = (
        f"{'scene':<14} {'profile':<10} {'plan':<12} {'seeds':>5}  {'best error':>11}  "
        "probes to reach the raster (median / worst seed)"
    )
    lines = [header, "-" * len(header)]
    for group in groups:
        raster = group["raster"]
        mark = raster["mean_mm"] if raster else None
        for plan in group["plans"]:
            best = min((p["mean_mm"] for p in plan["points"]), default=math.nan)
            if plan["kind"] == "raster" and raster is not None and plan["plan"] == raster["plan"]:
                reach_text = f"{raster['probes']} probes, mean error {mark:.3f} mm (the mark)"
            elif plan["kind"] == "raster":
                reach_text = "-"
            else:
                median = _reach_text(plan["reach_median"], mark)
                worst = _reach_text(plan["reach_worst"], mark)
                reach_text = f"{median} / {worst}"
                if plan["worst_seed"] is not None and len(plan["seeds"]) > 1:
                    reach_text += f" (seed {plan['worst_seed']})"
            if plan["failed_seeds"]:
                reach_text += f"; failed: seed {', '.join(map(str, plan['failed_seeds']))}"
            lines.append(
                f"{group['scene'][:14]:<14} {group['profile'][:10]:<10} {plan['plan'][:12]:<12} "
                f"{len(plan['seeds']):>5}  {best:>8.3f} mm  {reach_text}"
            )
    return "\n".join(lines)


def plot_group(group: dict[str, Any], path: Path) -> None:
    """Mean boundary error against probes and against scan time for one (scene,
    profile): each plan's median over seeds, the band from its best to worst seed, the
    raster as a star and its error as the mark."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import ScalarFormatter

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    raster = group["raster"]
    errors = [p["mean_mm"] for plan in group["plans"] for p in plan["points"]]
    errors += [
        v for plan in group["plans"] for p in plan["points"] for v in p["mean_mm_by_seed"].values()
    ]
    logarithmic = bool(errors) and min(errors) > 0  # an exact boundary (0 mm) cannot be shown
    for ax, key, label in (
        (axes[0], "probes", "probes"),
        (axes[1], "scan_s", "simulated scan time (s)"),
    ):
        for plan in group["plans"]:
            if plan["kind"] == "raster" or not plan["points"]:
                continue
            xs = [p[key] for p in plan["points"]]
            (line,) = ax.plot(
                xs, [p["mean_mm"] for p in plan["points"]], "o-", ms=3, label=plan["plan"]
            )
            if len(plan["seeds"]) > 1:
                best = [min(p["mean_mm_by_seed"].values()) for p in plan["points"]]
                worst = [p["mean_mm_worst"] for p in plan["points"]]
                ax.fill_between(xs, best, worst, color=line.get_color(), alpha=0.15, lw=0)
        if raster is not None:
            ax.plot([raster[key]], [raster["mean_mm"]], "k*", ms=12, label="raster")
            ax.axhline(raster["mean_mm"], color="k", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(ScalarFormatter())
        if logarithmic:
            ax.set_yscale("log")
            ax.yaxis.set_major_formatter(ScalarFormatter())
            ax.yaxis.set_minor_formatter(ScalarFormatter())
        else:
            ax.set_ylim(bottom=0.0)
        ax.set_xlabel(label)
        ax.set_ylabel("mean boundary error (mm)")
        ax.grid(True, which="both", alpha=0.3)
    if raster is not None:
        axes[0].axvline(
            raster["probes"] / 10, color="g", lw=0.8, ls="--", label="1/10 of the raster"
        )
    axes[0].legend(fontsize=8)
    fig.suptitle(
        f"{group['scene']} ({group['profile']}): boundary error against probes and scan time"
        " (median over seeds; band: best to worst seed)"
    )
    fig.savefig(path, dpi=90)
    plt.close(fig)
