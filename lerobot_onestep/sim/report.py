"""Result tables (markdown) and success-rate bar plots for evaluation summaries."""

from __future__ import annotations

import json
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .pointmass_env import route_share_chance

TABLE_COLUMNS = ("task", "method", "NFE", "success", "95% CI", "mean length", "chunk latency (ms)")
# Added when any row was scored for mode commitment (the multimodal tasks).
MULTIMODAL_COLUMNS = ("mode commitment", "routes", "mean jerk", "route-share distance")


def seed_groups(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows grouped by (task, method, step) over their training seeds, in order of first appearance.

    Each group has `task`, `method`, `step`, `num_inference_steps`, `seeds` and `success` (the per-seed
    success rates, in seed order), `mean` and `sd` (the sample standard deviation, 0 for one seed), `min`
    and `max`, and the means of `mode_commitment`, `route_share_distance` and each stage of
    `progress_rates` over the seeds that have them (None where none has). Rows written before seeds existed count as one seed, None.
    """
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["method"], r.get("step")), []).append(r)
    out = []
    for (task, method, step), members in groups.items():
        members = sorted(members, key=lambda r: -1 if r.get("seed") is None else r["seed"])
        success = [r["success_rate"] for r in members]

        def mean_of(key: str) -> float | None:
            values = [r[key] for r in members if r.get(key) is not None]
            return statistics.fmean(values) if values else None

        progress = [r["progress_rates"] for r in members if r.get("progress_rates")]
        out.append({
            "task": task,
            "method": method,
            "step": step,
            "num_inference_steps": members[0].get("num_inference_steps"),
            "seeds": [r.get("seed") for r in members],
            "success": success,
            "mean": statistics.fmean(success),
            "sd": statistics.stdev(success) if len(success) > 1 else 0.0,
            "min": min(success),
            "max": max(success),
            "mode_commitment": mean_of("mode_commitment"),
            "route_share_distance": mean_of("route_share_distance"),
            # Each stage's rate, the mean over the seeds that report progress (None where none does).
            "progress_rates": {stage: statistics.fmean(p[stage] for p in progress) for stage in progress[0]}
            if progress
            else None,
        })
    return out


def seed_cell(group: dict[str, Any]) -> str:
    """A group of `seed_groups` as a table cell: "mean ± sd (n seeds: each seed's rate)"."""
    each = "/".join(f"{v:.2f}" for v in group["success"])
    return f"{group['mean']:.2f} ± {group['sd']:.2f} ({len(group['success'])} seeds: {each})"


def table_row(
    row: dict[str, Any],
    multimodal: bool = False,
    with_step: bool = False,
    with_seed: bool = False,
    with_progress: bool = False,
) -> list[str]:
    """One evaluation summary (with `method` added) as table cells; `with_step` adds its training step,
    `with_seed` its training seed, `with_progress` its `progress_cell`."""
    low, high = row["success_ci95"]
    extra = []
    if multimodal:
        if "mode_commitment" in row:
            routes = ", ".join(f"{k} {v}" for k, v in row["route_counts"].items())
            extra = [f"{row['mode_commitment']:.2f}", routes, f"{row['mean_jerk']:.3g}", _distance(row)]
        else:
            extra = ["-", "-", "-", "-"]
    return [
        row["task"],
        row["method"],
        *([str(row.get("step", "-"))] if with_step else []),
        *([str(row.get("seed", "-"))] if with_seed else []),
        "-" if row.get("num_inference_steps") is None else str(row["num_inference_steps"]),
        f"{row['success_rate']:.2f} ({row['successes']}/{row['n_episodes']})",
        f"[{low:.2f}, {high:.2f}]",
        f"{row['mean_episode_length']:.1f}",
        f"{row['median_chunk_latency_ms']:.1f}",
        *extra,
        *([progress_cell(row.get("progress_rates"))] if with_progress else []),
    ]


def _distance(row: dict[str, Any]) -> str:
    """A row's route-share distance to its demonstrations, "-" when it has none (no committed rollout, or
    results written before the demonstrations' routes were recorded with them)."""
    distance = row.get("route_share_distance")
    return "-" if distance is None else f"{distance:.2f}"


def progress_cell(rates: dict[str, float] | None) -> str:
    """A row's `progress_rates` as "grasped 0.40 / lifted 0.20 / ...", "-" when it has none."""
    return "-" if not rates else " / ".join(f"{stage} {rate:.2f}" for stage, rate in rates.items())


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """A GitHub-markdown table of evaluation summaries (with mode commitment, routes and jerk columns
    when any row has them, a progress column when any row reports how far its episodes got, a
    training-step column when the rows are a learning curve, and a seed column when they come from
    several training seeds)."""
    multimodal = any("mode_commitment" in r for r in rows)
    with_progress = any(r.get("progress_rates") for r in rows)
    with_step = len({r.get("step") for r in rows}) > 1
    with_seed = len({r.get("seed") for r in rows} - {None}) > 1  # rows without one: the default seed
    columns = [*TABLE_COLUMNS[:2], *(["step"] if with_step else []), *(["seed"] if with_seed else []), *TABLE_COLUMNS[2:]]
    header = [*columns, *(MULTIMODAL_COLUMNS if multimodal else ()), *(["progress"] if with_progress else [])]
    cells = [header, *(table_row(r, multimodal, with_step, with_seed, with_progress) for r in rows)]
    widths = [max(len(line[i]) for line in cells) for i in range(len(header))]

    def fmt(line: list[str]) -> str:
        return "| " + " | ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)) + " |"

    rule = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([fmt(cells[0]), rule, *(fmt(line) for line in cells[1:])])


def _error_bar(row: dict[str, Any]) -> tuple[float, float]:
    """(below, above) of a row's success rate to its 95% interval, never negative: results written before
    the Wilson bound at 0/n and n/n was exact can hold a bound a rounding error past the rate."""
    low, high = row["success_ci95"]
    return max(0.0, row["success_rate"] - low), max(0.0, high - row["success_rate"])


def _save_figure(fig, path: str | Path, dpi: int) -> Path:
    """Write `fig` to `path` (creating its folder) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_success(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "Meta-World success rate") -> Path:
    """Grouped bars of success rate per task and method, with 95% Wilson intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
            r = max(match, key=lambda row: row.get("step", 0))  # a learning curve's last point
            below, above = _error_bar(r)
            xs.append(i + (j - (len(methods) - 1) / 2) * width)
            heights.append(r["success_rate"])
            errors[0].append(below)
            errors[1].append(above)
        ax.bar(xs, heights, width=width * 0.95, yerr=errors, capsize=3, label=method)  # lists: a 2 x 1 array warns in matplotlib
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(title)
    ax.legend(fontsize=8, ncols=min(4, len(methods)), loc="upper left", bbox_to_anchor=(0, -0.12))
    fig.tight_layout()
    return _save_figure(fig, path, dpi=120)


def plot_success_latency(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "Success and latency") -> Path:
    """Success rate (95% Wilson interval) against median per-chunk latency, one point per row.

    One-step inference exists for its latency, so this is the demo's picture: the same checkpoint at
    1 and at 10 NFE, each point labelled with its method and NFE, latency on a log axis.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 3.8))
    for r in rows:
        below, above = _error_bar(r)
        latency = r["median_chunk_latency_ms"]
        nfe = r.get("num_inference_steps")
        label = f"{r['method']}" + ("" if nfe is None or f"@{nfe}" in r["method"] else f" ({nfe} NFE)")
        ax.errorbar(
            [latency], [r["success_rate"]], yerr=[[below], [above]],
            marker="o", markersize=7, capsize=4, linestyle="none", label=label,
        )
        text = f"{nfe} NFE: {r['success_rate']:.2f}, {latency:.1f} ms" if nfe is not None else f"{latency:.1f} ms"
        ax.annotate(text, (latency, r["success_rate"]), textcoords="offset points", xytext=(8, -14), fontsize=8)
    ax.set_xscale("log")
    latencies = [r["median_chunk_latency_ms"] for r in rows]
    ax.set_xlim(min(latencies) / 2.5, max(latencies) * 4)
    ax.set_ylim(-0.02, 1.08)
    ax.set_xlabel("median latency per action chunk (ms, log scale)")
    ax.set_ylabel("success rate (95% CI)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _save_figure(fig, path, dpi=120)


def write_report(
    rows: Sequence[dict[str, Any]], out_dir: str | Path, meta: dict[str, Any], title: str, latency: bool = False
) -> dict[str, Path]:
    """Write results.json (`meta` and the rows, per-episode detail included), results.md and success.png,
    and learning_curves.png when the rows come from several training steps. success.png holds bars of
    success per task and method, or with `latency` success against per-chunk latency (the demo's)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"json": out_dir / "results.json", "markdown": out_dir / "results.md", "plot": out_dir / "success.png"}
    paths["json"].write_text(json.dumps({**meta, "results": list(rows)}, indent=2))
    paths["markdown"].write_text(f"# {title}\n\n{markdown_table(rows)}\n")
    # The benchmark's bars compare methods per task; the demo's one task shows what one step buys.
    (plot_success_latency if latency else plot_success)(rows, paths["plot"], title=title)
    if len({r.get("step") for r in rows}) > 1:
        paths["curves"] = plot_learning_curves(rows, out_dir / "learning_curves.png", title=title)
    return paths


def plot_learning_curves(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "Learning curves") -> Path:
    """Success rate (with 95% Wilson intervals) and, on multimodal tasks, mode commitment against the
    training step of each row, one line per method, one column of panels per task. A method trained with
    several seeds is drawn as its mean over the seeds, with bars from the lowest to the highest seed and
    each seed as a small dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    multimodal = any("mode_commitment" in r for r in rows)
    n_rows = 2 if multimodal else 1
    fig, axes = plt.subplots(n_rows, len(tasks), figsize=(4.2 * len(tasks), 3.0 * n_rows), squeeze=False)
    for j, task in enumerate(tasks):
        for method in methods:
            mine = [r for r in rows if r["task"] == task and r["method"] == method]
            points = sorted(seed_groups(mine), key=lambda g: g["step"] or 0)
            if not points:
                continue
            steps = [g["step"] or 0 for g in points]
            success = [g["mean"] for g in points]
            if any(len(g["success"]) > 1 for g in points):
                bars = [(g["mean"] - g["min"], g["max"] - g["mean"]) for g in points]
            else:  # one seed: its 95% Wilson interval
                bars = [_error_bar(next(r for r in mine if r.get("step") == g["step"])) for g in points]
            # One colour per method across panels: the legend is drawn once, in the first panel.
            color = f"C{methods.index(method) % 10}"
            axes[0, j].errorbar(
                steps, success, yerr=[[b[0] for b in bars], [b[1] for b in bars]], marker="o", capsize=3,
                label=method, color=color,
            )
            for g in points:
                if len(g["success"]) > 1:
                    axes[0, j].scatter([g["step"] or 0] * len(g["success"]), g["success"], s=6, color=color, alpha=0.5)
            if multimodal and all(g["mode_commitment"] is not None for g in points):
                axes[1, j].plot(steps, [g["mode_commitment"] for g in points], marker="o", label=method, color=color)
        axes[0, j].set_title(task)
        axes[0, j].set_ylabel("success rate (95% CI)")
        for i in range(n_rows):
            axes[i, j].set_ylim(-0.02, 1.05)
            axes[i, j].set_xscale("log")
            axes[i, j].set_xlabel("training steps")
        if multimodal:
            axes[1, j].set_ylabel("mode commitment")
            if not any("mode_commitment" in r for r in rows if r["task"] == task):
                axes[1, j].axis("off")  # a unimodal task has no routes to commit to
    handles = {h.get_label(): h for ax in axes[0] for h in ax.get_legend_handles_labels()[0]}
    axes[0, 0].legend([handles[m] for m in methods if m in handles], [m for m in methods if m in handles],
                      fontsize=7, loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    return _save_figure(fig, path, dpi=110)


def learning_curve_table(rows: Sequence[dict[str, Any]], task: str) -> str:
    """One task's learning curves as a compact markdown table: a row per method (in the order of first
    appearance), a column per training step, cells "success [95% CI]" (and "/ mode commitment" on a
    multimodal task); "-" where a method was not evaluated at a step. A cell of several training seeds
    is `seed_cell`'s "mean ± sd (n seeds: each)", its commitment the seeds' mean."""
    rows = [r for r in rows if r["task"] == task]
    steps = sorted({r.get("step", 0) for r in rows})
    methods = list(dict.fromkeys(r["method"] for r in rows))
    multimodal = any("mode_commitment" in r for r in rows)
    lines = [
        "| method | NFE | " + " | ".join(f"{s:,} steps" for s in steps) + " |",
        "| --- | --- | " + " | ".join("---" for _ in steps) + " |",
    ]
    for method in methods:
        mine = [r for r in rows if r["method"] == method]
        by_step = {r.get("step", 0): r for r in mine}
        groups = {g["step"] if g["step"] is not None else 0: g for g in seed_groups(mine)}
        cells = []
        for step in steps:
            r, group = by_step.get(step), groups.get(step)
            if r is None:
                cells.append("-")
                continue
            if len(group["success"]) > 1:
                commitment = group["mode_commitment"]
                cells.append(seed_cell(group) + (f" / {commitment:.2f}" if multimodal and commitment is not None else ""))
                continue
            low, high = r["success_ci95"]
            commitment = f" / {r['mode_commitment']:.2f}" if multimodal and "mode_commitment" in r else ""
            cells.append(f"{r['success_rate']:.2f} [{low:.2f}, {high:.2f}]{commitment}")
        nfe = next(iter(by_step.values())).get("num_inference_steps")
        lines.append(f"| {method} | {'-' if nfe is None else nfe} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def progress_table(rows: Sequence[dict[str, Any]], task: str) -> str:
    """How far one task's episodes got, a row per method and training step: each stage's rate (the mean
    over the training seeds) beside success. Empty when no row of the task reports progress."""
    groups = [g for g in seed_groups([r for r in rows if r["task"] == task]) if g["progress_rates"]]
    if not groups:
        return ""
    stages = list(groups[0]["progress_rates"])
    lines = [
        "| method | step | seeds | " + " | ".join(stages) + " |",
        "| --- | --- | --- | " + " | ".join("---" for _ in stages) + " |",
    ]
    for g in groups:
        rates = " | ".join(f"{g['progress_rates'][stage]:.2f}" for stage in stages)
        lines.append(f"| {g['method']} | {g['step'] if g['step'] is not None else '-'} | {len(g['seeds'])} | {rates} |")
    return "\n".join(lines)


def route_share_table(rows: Sequence[dict[str, Any]], task: str) -> str:
    """A markdown table of the routes `task`'s rollouts took, per method and training step: the count of
    each route and of blends, mode commitment and the route-share distance to the demonstrations
    (`pointmass_env.route_share_distance`), headed by the demonstrations' own counts; methods in order of
    appearance, each with its steps together. Where the demonstrations' counts are known, a last column gives
    the distance chance alone would give a policy that samples their mix exactly, with as many committed
    rollouts as the row (`pointmass_env.route_share_chance`: its mean / its 95th percentile). Empty when no
    row of `task` was scored for routes."""
    scored = [r for r in rows if r["task"] == task and "route_counts" in r]
    if not scored:
        return ""
    order = {method: i for i, method in enumerate(dict.fromkeys(r["method"] for r in scored))}
    scored.sort(key=lambda r: (order[r["method"]], r.get("step") or 0, r.get("seed") or 0))  # a method's steps together
    with_seed = len({r.get("seed") for r in scored} - {None}) > 1
    demos = next((r["demo_route_counts"] for r in scored if "demo_route_counts" in r), None)
    labels = list(dict.fromkeys([*(demos or {}), *(k for r in scored for k in r["route_counts"] if k != "blend")]))
    labels.append("blend")
    seed_head, seed_rule = ("seed | ", "--- | ") if with_seed else ("", "")
    chance_head, chance_rule = (" chance (mean / 95%) |", " --- |") if demos else ("", "")
    lines = [
        "| method | step | " + seed_head + " / ".join(labels) + " | mode commitment | route-share distance |" + chance_head,
        "| --- | --- | " + seed_rule + "--- | --- | --- |" + chance_rule,
    ]
    if demos:
        lines.append(
            "| demonstrations | - | " + ("- | " if with_seed else "") + " / ".join(str(demos.get(k, 0)) for k in labels)
            + " | 1.00 | 0.00 | - |"
        )
    routes = tuple(demos or ())
    for r in scored:
        counts = " / ".join(str(r["route_counts"].get(k, 0)) for k in labels)
        seed = f"{r.get('seed', '-')} | " if with_seed else ""
        chance = ""
        if demos:
            committed = sum(int(r["route_counts"].get(k, 0)) for k in routes)
            chance = " - |"
            if committed:
                mean, high = route_share_chance(demos, committed, routes)
                chance = f" {mean:.2f} / {high:.2f} |"
        lines.append(
            f"| {r['method']} | {r.get('step', '-')} | {seed}{counts} | {r['mode_commitment']:.2f} | {_distance(r)} |"
            + chance
        )
    return "\n".join(lines)


def labelled_rows(result: str) -> list[dict[str, Any]]:
    """The rows of a results file named `PATH` or `PATH=LABEL`; with a label, each method is renamed
    "method (LABEL)"."""
    path, sep, label = result.partition("=")
    rows = json.loads(Path(path).read_text())["results"]
    return [{**r, "method": f"{r['method']} ({label})"} for r in rows] if sep else rows


def main(argv: Sequence[str] | None = None) -> None:
    """`python -m lerobot_onestep.sim.report RESULTS.json [...] [--figure PNG]`: the learning-curve tables
    of `bench success --eval-at` results (one table per task, rows of all files together; multimodal tasks
    also get a table of their routes) and their figure."""
    import argparse

    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument(
        "results",
        nargs="+",
        help="results.json files written by `bench success`; PATH=LABEL appends ' (LABEL)' to the method names of "
        "that file's rows, so that runs of one method with other flags (a learning rate, say) get rows of their own",
    )
    parser.add_argument("--figure", help="draw the learning curves of all rows here")
    parser.add_argument("--title", default="Learning curves")
    args = parser.parse_args(argv)
    rows = [r for result in args.results for r in labelled_rows(result)]
    for task in dict.fromkeys(r["task"] for r in rows):
        n = {r["n_episodes"] for r in rows if r["task"] == task}
        print(f"**{task}** ({'/'.join(map(str, sorted(n)))} episodes)\n\n{learning_curve_table(rows, task)}\n")
        if routes := route_share_table(rows, task):
            print(f"Routes of **{task}**:\n\n{routes}\n")
        if progress := progress_table(rows, task):
            print(f"How far the episodes of **{task}** got:\n\n{progress}\n")
    if args.figure:
        print(f"Wrote {plot_learning_curves(rows, args.figure, title=args.title)}")


if __name__ == "__main__":
    main()
