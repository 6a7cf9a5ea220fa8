"""The demo's results picture: success against per-chunk latency at each NFE, next to the table."""

from __future__ import annotations

import json

import matplotlib.figure
import pytest

from lerobot_onestep.sim.report import write_report


def row(nfe: int, success: float, latency_ms: float) -> dict:
    return {
        "task": "reach-v3", "method": f"onestep_flow@{nfe}", "num_inference_steps": nfe,
        "success_rate": success, "successes": int(success * 50), "n_episodes": 50,
        "success_ci95": [success - 0.1, min(1.0, success + 0.05)], "mean_episode_length": 60.0,
        "median_chunk_latency_ms": latency_ms,
    }


@pytest.fixture
def saved_figures(monkeypatch):
    figures = []
    save = matplotlib.figure.Figure.savefig

    def record(self, *args, **kwargs):
        figures.append(self)
        return save(self, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    return figures


def test_demo_picture_plots_success_against_latency_for_each_nfe(tmp_path, saved_figures):
    rows = [row(1, 0.94, 8.8), row(10, 0.96, 70.5)]
    paths = write_report(rows, tmp_path, {"task": "reach-v3"}, title="demo", latency=True)
    assert paths["plot"] == tmp_path / "success.png" and paths["plot"].stat().st_size > 0
    (fig,) = saved_figures
    (ax,) = fig.axes
    assert ax.get_xscale() == "log" and "latency" in ax.get_xlabel() and "success" in ax.get_ylabel()
    points = sorted((line.get_xdata()[0], line.get_ydata()[0]) for line in ax.get_lines() if line.get_marker() == "o")
    assert points == [(8.8, 0.94), (70.5, 0.96)]
    labels = " ".join(text.get_text() for text in ax.texts)
    assert "1 NFE: 0.94, 8.8 ms" in labels and "10 NFE: 0.96, 70.5 ms" in labels
    # the table stays, latency column included
    table = (tmp_path / "results.md").read_text()
    assert "| onestep_flow@1 " in table and "chunk latency (ms)" in table and "70.5" in table
    assert json.loads((tmp_path / "results.json").read_text())["results"] == rows


def test_benchmark_picture_stays_success_bars(tmp_path, saved_figures):
    write_report([row(1, 0.5, 3.0)], tmp_path, {}, title="bench")
    (fig,) = saved_figures
    assert fig.axes[0].get_xscale() == "linear" and len(fig.axes[0].patches) == 1


def test_learning_curve_tables_and_figure_from_several_results_files(tmp_path, capsys):
    from lerobot_onestep.sim.report import learning_curve_table, main

    def curve_row(method, step, success, commitment):
        return {**row(1, success, 3.0), "task": "pointmass-bimodal", "method": method, "step": step,
                "mode_commitment": commitment}

    first = [curve_row("fm10", 1000, 0.8, 0.9), curve_row("fm10", 3000, 1.0, 1.0)]
    second = [curve_row("onestep_flow_distill", 1000, 0.3, 0.7)]
    table = learning_curve_table(first + second, "pointmass-bimodal")
    assert table.splitlines()[0] == "| method | NFE | 1,000 steps | 3,000 steps |"
    assert "| fm10 | 1 | 0.80 [0.70, 0.85] / 0.90 | 1.00 [0.90, 1.00] / 1.00 |" in table
    assert "| onestep_flow_distill | 1 | 0.30 [0.20, 0.35] / 0.70 | - |" in table
    paths = []
    for i, rows in enumerate((first, second)):
        paths.append(tmp_path / f"r{i}.json")
        paths[-1].write_text(json.dumps({"results": rows}))
    main([str(p) for p in paths] + ["--figure", str(tmp_path / "curves.png")])
    out = capsys.readouterr().out
    assert table in out and "(50 episodes)" in out
    assert (tmp_path / "curves.png").stat().st_size > 0


def test_learning_curves_keep_one_colour_per_method_across_tasks(tmp_path, saved_figures):
    from matplotlib.colors import to_hex

    from lerobot_onestep.sim.report import plot_learning_curves

    def curve_row(task, method, step):
        return {**row(1, 0.5, 3.0), "task": task, "method": method, "step": step}

    rows = [curve_row("a", m, s) for m in ("fm10", "distill") for s in (1, 2)]
    rows += [curve_row("b", "distill", s) for s in (1, 2)]  # the second task has only the second method
    plot_learning_curves(rows, tmp_path / "c.png")
    (fig,) = saved_figures
    colour = {}
    for ax in fig.axes:
        for bars in ax.containers:  # one errorbar per method and task
            colour.setdefault(bars.get_label(), set()).add(to_hex(bars.lines[0].get_color()))
    assert all(len(c) == 1 for c in colour.values()) and colour["fm10"] != colour["distill"]
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["fm10", "distill"]


def test_route_table_and_column_show_the_distance_to_the_demonstrations_routes(tmp_path, capsys):
    from lerobot_onestep.sim.pointmass_env import route_share_chance
    from lerobot_onestep.sim.report import main, markdown_table, route_share_table

    def routed(method, counts, distance):
        return {**row(1, 0.5, 3.0), "task": "pointmass-bimodal", "method": method, "step": 1000,
                "mode_commitment": 1 - counts.get("blend", 0) / 100, "route_counts": counts, "mean_jerk": 9.0,
                "demo_route_counts": {"left": 43, "right": 57}, "route_share_distance": distance}

    rows = [routed("act", {"right": 100}, 0.43), routed("fm10", {"blend": 2, "left": 44, "right": 54}, 0.02)]
    rows.append({**rows[1], "method": "old"})
    del rows[2]["route_share_distance"]  # written before the demos' routes were recorded
    table = route_share_table(rows, "pointmass-bimodal").splitlines()
    assert table[0] == (
        "| method | step | left / right / blend | mode commitment | route-share distance | chance (mean / 95%) |"
    )
    assert table[2] == "| demonstrations | - | 43 / 57 / 0 | 1.00 | 0.00 | - |"
    # The last column: what sampling the demos' 43 / 57 exactly scores by chance with the row's committed count.
    act_chance, fm_chance = (route_share_chance({"left": 43, "right": 57}, n) for n in (100, 98))
    assert act_chance == pytest.approx((0.039, 0.10), abs=0.001) and fm_chance[1] >= act_chance[1]
    assert table[3] == f"| act | 1000 | 0 / 100 / 0 | 1.00 | 0.43 | {act_chance[0]:.2f} / {act_chance[1]:.2f} |"
    assert table[4] == f"| fm10 | 1000 | 44 / 54 / 2 | 0.98 | 0.02 | {fm_chance[0]:.2f} / {fm_chance[1]:.2f} |"
    assert table[5].endswith("| 0.98 | - | 0.04 / 0.10 |")
    nothing = {**rows[0], "route_counts": {"blend": 100}, "mode_commitment": 0.0, "route_share_distance": None}
    assert route_share_table([nothing], "pointmass-bimodal").splitlines()[3].endswith("| 0.00 | - | - |")
    assert route_share_table(rows, "push-v3") == ""
    header, _, first, *_ = markdown_table(rows).splitlines()
    assert header.rstrip(" |").endswith("route-share distance") and first.rstrip(" |").endswith("0.43")
    (tmp_path / "r.json").write_text(json.dumps({"results": rows}))
    main([str(tmp_path / "r.json")])
    assert "Routes of **pointmass-bimodal**" in capsys.readouterr().out


def test_several_training_seeds_give_mean_spread_and_each_seed(tmp_path, saved_figures):
    from lerobot_onestep.sim.report import learning_curve_table, markdown_table, plot_learning_curves, seed_groups

    def seeded(method, step, seed, success, distance=None):
        r = {**row(1, success, 3.0), "task": "pointmass-bimodal", "method": method, "step": step, "seed": seed,
             "mode_commitment": 1.0, "route_counts": {"left": 1}, "mean_jerk": 1.0}
        if distance is not None:
            r["route_share_distance"] = distance
        return r

    rows = [seeded("fm10", 1000, s, v, d) for s, v, d in ((1001, 0.8, 0.1), (1000, 0.6, 0.3), (1002, 1.0, None))]
    rows.append(seeded("act", 1000, 1000, 0.9))
    fm10, act = seed_groups(rows)
    assert fm10["seeds"] == [1000, 1001, 1002] and fm10["success"] == [0.6, 0.8, 1.0]
    assert fm10["mean"] == pytest.approx(0.8) and fm10["sd"] == pytest.approx(0.2)
    assert (fm10["min"], fm10["max"]) == (0.6, 1.0)
    assert fm10["route_share_distance"] == pytest.approx(0.2)  # over the seeds that have one
    assert act["sd"] == 0.0 and act["route_share_distance"] is None
    table = learning_curve_table(rows, "pointmass-bimodal")
    assert "| fm10 | 1 | 0.80 ± 0.20 (3 seeds: 0.60/0.80/1.00) / 1.00 |" in table
    assert "| act | 1 | 0.90 [0.80, 0.95] / 1.00 |" in table  # one seed keeps its Wilson interval
    assert "| seed |" in markdown_table(rows).replace("seed  ", "seed ")
    plot_learning_curves(rows, tmp_path / "c.png")
    (fig,) = saved_figures
    bars = {c.get_label(): c for c in fig.axes[0].containers}
    (mean,) = bars["fm10"].lines[0].get_ydata()
    assert mean == pytest.approx(0.8)
    segment = bars["fm10"].lines[2][0].get_segments()[0]  # the bar spans the lowest to the highest seed
    assert [y for _, y in segment] == pytest.approx([0.6, 1.0])


def test_report_labels_keep_runs_of_one_method_with_other_flags_apart(tmp_path, capsys):
    from lerobot_onestep.sim.report import main

    for name, success in (("slow", 0.4), ("fast", 0.9)):
        (tmp_path / f"{name}.json").write_text(json.dumps({"results": [{**row(1, success, 3.0), "method": "fm1", "step": 1000}]}))
    main([f"{tmp_path / 'slow.json'}=lr 2e-4 cosine", f"{tmp_path / 'fast.json'}=lr 1e-3 wsd"])
    out = capsys.readouterr().out
    assert "| fm1 (lr 2e-4 cosine) | 1 | 0.40 [0.30, 0.45] |" in out
    assert "| fm1 (lr 1e-3 wsd) | 1 | 0.90 [0.80, 0.95] |" in out
    assert "seeds" not in out  # not merged into one method's seeds
