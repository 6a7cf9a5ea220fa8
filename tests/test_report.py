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
