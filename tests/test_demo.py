"""`lerobot-onestep demo` reruns: a finished training run is reused or kept, never deleted."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_onestep.sim import benchmark
from lerobot_onestep.sim.demos import DEMO_INFO_FILE
from lerobot_onestep.sim.train import lerobot_train_command

ROW = {
    "task": "reach-v3", "success_rate": 1.0, "successes": 2, "n_episodes": 2, "success_ci95": [0.3, 1.0],
    "mean_episode_length": 10.0, "median_chunk_latency_ms": 1.0,
}


@pytest.fixture
def demo(monkeypatch, tmp_path):
    """run_demo with its three stages faked: demos are a record, training writes what lerobot-train
    writes (the checkpoint's config.json and a log whose first line is the command), evaluation a row."""
    trained = []

    def prepare_demos(task, root, n_episodes):
        info = root / DEMO_INFO_FILE
        if not info.exists() or json.loads(info.read_text())["n"] != n_episodes:
            info.parent.mkdir(parents=True, exist_ok=True)
            info.write_text(json.dumps({"n": n_episodes, "seeds": list(range(n_episodes))}))
        return root

    def train_policy(data_root, run_dir, flags, *, steps, batch_size, log_freq):
        assert not run_dir.exists(), "lerobot-train refuses an existing output_dir"
        checkpoint = run_dir / "checkpoints" / "last" / "pretrained_model"
        checkpoint.mkdir(parents=True)
        (checkpoint / "config.json").write_text(json.dumps({"steps": steps}))
        command = lerobot_train_command(data_root, run_dir, flags, steps=steps, batch_size=batch_size, log_freq=log_freq)
        run_dir.with_name(run_dir.name + ".log").write_text(" ".join(command) + "\nstep: done\n")
        trained.append(steps)
        return checkpoint

    monkeypatch.setattr(benchmark, "prepare_demos", prepare_demos)
    monkeypatch.setattr(benchmark, "train_policy", train_policy)
    monkeypatch.setattr(benchmark, "evaluate_policy", lambda *args, num_inference_steps, **kwargs: {**ROW, "num_inference_steps": num_inference_steps})
    def write_report(rows, out, meta, title, latency=False):
        assert latency, "the demo's picture is success against latency"
        return {"json": "j", "markdown": "m", "plot": "p"}

    monkeypatch.setattr(benchmark, "write_report", write_report)
    out = tmp_path / "demo"

    def run(steps=5, episodes_train=3, **kwargs):
        return benchmark.run_demo(out, steps=steps, episodes_train=episodes_train, episodes_eval=2, **kwargs)

    return run, out / "train", trained


def kept_runs(train: Path) -> list[Path]:
    return sorted(p for p in train.iterdir() if p.name.startswith("onestep_flow.") and not p.name.endswith(".log"))


def test_a_rerun_of_the_same_demo_reuses_the_finished_run(demo, capsys):
    run, train, trained = demo
    run()
    run()
    assert trained == [5]
    assert "Reusing the finished training run" in capsys.readouterr().out
    assert kept_runs(train) == []


@pytest.mark.parametrize(
    "second",
    [{"steps": 7}, {"retrain": True}, {"episodes_train": 4}],
    ids=["other steps", "--retrain", "regenerated demos"],
)
def test_a_rerun_that_trains_again_keeps_the_previous_run(demo, capsys, second):
    run, train, trained = demo
    run()
    first_log = (train / "onestep_flow.log").read_text()
    run(**second)
    assert len(trained) == 2
    (kept,) = kept_runs(train)
    assert (kept / "checkpoints" / "last" / "pretrained_model" / "config.json").exists()
    assert kept.with_name(kept.name + ".log").read_text() == first_log
    assert f"moved it to {kept}" in capsys.readouterr().out


def test_fresh_dir_deletes_by_default_and_keeps_every_run_aside(tmp_path):
    run_dir = tmp_path / "run"
    for _ in range(2):
        run_dir.mkdir()
        run_dir.with_name("run.log").write_text("log")
        assert benchmark._fresh_dir(run_dir, keep=True) is not None
    assert len(list(tmp_path.glob("run.*.log"))) == 2 and not run_dir.exists()
    assert benchmark._fresh_dir(run_dir, keep=True) is None
    run_dir.mkdir()
    assert benchmark._fresh_dir(run_dir) == run_dir and not run_dir.exists()
