"""Result tables (markdown) and success-rate bar plots for evaluation summaries."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

TABLE_COLUMNS = ("task", "method", "NFE", "success", "95% CI", "mean length", "chunk latency (ms)")
# Added when any row was scored for mode commitment (the multimodal tasks).
MULTIMODAL_COLUMNS = ("mode commitment", "routes", "mean jerk")


def table_row(row: dict[str, Any], multimodal: bool = False) -> list[str]:
    """One evaluation summary (with `method` added) as table cells."""
    low, high = row["success_ci95"]
    extra = []
    if multimodal:
        if "mode_commitment" in row:
            routes = ", ".join(f"{k} {v}" for k, v in row["route_counts"].items())
            extra = [f"{row['mode_commitment']:.2f}", routes, f"{row['mean_jerk']:.3g}"]
        else:
            extra = ["-", "-", "-"]
    return [
        row["task"],
        row["method"],
        "-" if row.get("num_inference_steps") is None else str(row["num_inference_steps"]),
        f"{row['success_rate']:.2f} ({row['successes']}/{row['n_episodes']})",
        f"[{low:.2f}, {high:.2f}]",
        f"{row['mean_episode_length']:.1f}",
        f"{row['median_chunk_latency_ms']:.1f}",
        *extra,
    ]


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """A GitHub-markdown table of evaluation summaries (with mode commitment, routes and jerk columns
    when any row has them)."""
    multimodal = any("mode_commitment" in r for r in rows)
    header = [*TABLE_COLUMNS, *(MULTIMODAL_COLUMNS if multimodal else ())]
    cells = [header, *(table_row(r, multimodal) for r in rows)]
    widths = [max(len(line[i]) for line in cells) for i in range(len(header))]

    def fmt(line: list[str]) -> str:
        return "| " + " | ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)) + " |"

    rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([fmt(cells[0]), rule, *(fmt(line) for line in cells[1:])])


def plot_success(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "Meta-World success rate") -> Path:
    """Grouped bars of success rate per task and method, with 95% Wilson intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 + 0.9 * len(tasks) * len(methods)), 3.6))
    for j, method in enumerate(methods):
        xs, heights, errors = [], [], [[], []]
        for i, task in enumerate(tasks):
            match = [r for r in rows if r["task"] == task and r["method"] == method]
            if not match:
                continue
            r = match[0]
            low, high = r["success_ci95"]
            xs.append(i + (j - (len(methods) - 1) / 2) * width)
            heights.append(r["success_rate"])
            errors[0].append(r["success_rate"] - low)
            errors[1].append(high - r["success_rate"])
        ax.bar(xs, heights, width=width * 0.95, yerr=np.array(errors), capsize=3, label=method)
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(title)
    ax.legend(fontsize=8, ncols=min(4, len(methods)), loc="upper left", bbox_to_anchor=(0, -0.12))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def write_report(
    rows: Sequence[dict[str, Any]], out_dir: str | Path, meta: dict[str, Any], title: str
) -> dict[str, Path]:
    """Write results.json (`meta` and the rows, per-episode detail included), results.md and success.png."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "results.json", "markdown": out_dir / "results.md", "plot": out_dir / "success.png"}
    paths["json"].write_text(json.dumps({**meta, "results": list(rows)}, indent=2))
    paths["markdown"].write_text(f"# {title}\n\n{markdown_table(rows)}\n")
    plot_success(rows, paths["plot"], title=title)
    return paths
