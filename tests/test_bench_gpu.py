"""`lerobot-onestep bench gpu`: the first GPU run's latency, compile and training stages, and its refusal on a CPU."""

from __future__ import annotations

import dataclasses
import json
import time

import pytest
import torch

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.bench import MODEL_SIZES
from lerobot_onestep.bench.gpu import PLANS, PRECISIONS, run_gpu_bench, time_compiled_chunks, time_eager_chunks
from lerobot_onestep.cli import build_parser, main


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def timings(entry) -> list[float]:
    """Every number under an "ms" key of a result, however deep."""
    found = []
    if isinstance(entry, dict):
        for key, value in entry.items():
            if key == "ms":
                found.extend(numbers(value))
            else:
                found.extend(timings(value))
    return found


def numbers(value) -> list[float]:
    if isinstance(value, dict):
        return [n for v in value.values() for n in numbers(v)]
    return [value]


def check_latency(latency: dict) -> None:
    onestep = latency["onestep_flow"]
    for precision in ("fp32", "bf16"):
        # Both NFEs, each with the 1-NFE conditioning cache on and off.
        assert set(onestep["ms"][precision]) == {"1", "1_uncached", "10", "10_uncached"}
        assert set(latency["diffusion"]["ms"][precision]) == {"ddim10", "ddpm100"}
        assert precision in latency["act"]["ms"]
    calls = onestep["ditx_calls"]
    assert calls["1"] == {"student": 0, "ema": 1} and calls["10"] == {"student": 0, "ema": 10}
    assert onestep["ditx_calls_ok"] is True
    assert onestep["params"] > 0 and latency["diffusion"]["params"] > 0 and latency["act"]["params"] > 0
    found = timings(latency)
    assert len(found) >= 2 * (4 + 2 + 1)
    assert all(isinstance(t, float) and t > 0 for t in found), found


def test_without_cuda_bench_gpu_refuses_and_names_the_missing_device(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    path = tmp_path / "gpu.json"
    with pytest.raises(SystemExit) as exit_info:
        main(["bench", "gpu", "--json", str(path), "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "needs a CUDA device" in err and "torch.cuda.is_available() is False" in err and "--tiny" in err
    with pytest.raises(ValueError, match="needs a CUDA device"):
        run_gpu_bench(path, out=tmp_path / "run")
    assert not path.exists() and not (tmp_path / "run").exists()  # refused before anything ran


def test_the_gpu_plan_is_the_paper_size_and_the_headline_harness():
    plan = PLANS["gpu"]
    config = OneStepFlowConfig(**MODEL_SIZES[plan.model])
    assert (config.n_layers, config.dim_model) == (12, 768)
    harness = build_parser().parse_args(["bench", "success"])
    assert (plan.task,) == tuple(harness.tasks) and plan.size == harness.size
    assert (plan.steps, plan.demos, plan.episodes) == (harness.steps, harness.demos, harness.episodes) == (3000, 30, 50)
    assert plan.eval_at == (1000, 3000) and plan.device == "cuda" and plan.compile_backend == "inductor"
    args = build_parser().parse_args(["bench", "gpu", "--json", "g.json", "--tiny"])
    assert (args.json, args.tiny, args.out) == ("g.json", True, "outputs/bench_gpu")


def test_tiny_latency_times_every_chunk_and_counts_ditx_calls():
    latency, timed = time_eager_chunks(PLANS["tiny"], log=lambda *a: None)
    check_latency(latency)
    assert latency["onestep_flow"]["model"] == {"n_layers": 2, "dim_model": 32, "n_heads": 2}
    assert latency["repeats"] == {"warmup": 1, "timed": 3}
    assert set(timed) == {"policy", "observation"}


def test_a_failing_compile_is_recorded_and_the_eager_chunk_restored():
    latency, timed = time_eager_chunks(dataclasses.replace(PLANS["tiny"], repeats=(0, 1)), log=lambda *a: None)
    policy = timed["policy"]

    def broken_backend(gm, example_inputs):
        raise RuntimeError("no compiler here")

    plan = dataclasses.replace(PLANS["tiny"], compile_backend=broken_backend)
    entry = time_compiled_chunks(plan, policy, timed["observation"], run_start=time.perf_counter(), log=lambda *a: None)
    assert entry["status"] == "unavailable"  # on the CPU; "error" on CUDA
    assert "no compiler here" in entry["reason"] and "fp32/1" in entry["reason"]
    assert "predict_action_chunk" not in vars(policy)  # the class's eager method again


def test_compiled_variants_past_the_time_budget_are_skipped_and_listed():
    latency, timed = time_eager_chunks(dataclasses.replace(PLANS["tiny"], repeats=(0, 1)), log=lambda *a: None)
    plan = dataclasses.replace(PLANS["tiny"], time_budget_s=0.0)
    entry = time_compiled_chunks(
        plan, timed["policy"], timed["observation"], run_start=time.perf_counter(), log=lambda *a: None
    )
    assert entry["status"] == "partial"
    assert entry["skipped"] == [f"{p}/{n}" for n in (1, 10) for p in PRECISIONS]
    assert entry["first_call_s"] == {} and timings(entry) == []


@pytest.mark.slow
def test_tiny_end_to_end_writes_one_json_with_timings_training_and_compile(tmp_path, capsys):
    path = tmp_path / "gpu.json"
    assert main(["bench", "gpu", "--tiny", "--json", str(path), "--out", str(tmp_path / "run")]) == 0
    result = json.loads(path.read_text())
    assert result["complete"] is True and result["tiny"] is True
    assert (result["device"], result["torch"]) == ("cpu", torch.__version__)
    check_latency(result["latency"])
    compiled = result["latency"]["onestep_flow"]["compiled"]
    assert compiled["backend"] == "aot_eager"
    if compiled["status"] == "ok":
        assert set(compiled["ms"]["fp32"]) == set(compiled["ms"]["bf16"]) == {"1", "10"}
        assert all(t > 0 for t in timings(compiled))
    else:
        assert compiled["status"] == "unavailable" and compiled["reason"]
    training = result["training"]
    assert (training["task"], training["method"]) == ("push-v3", "onestep_flow")
    assert (training["steps"], training["demos"], training["episodes"]) == (4, 2, 2)
    assert set(training["success"]) == {"2", "4"} and all(0 <= r <= 1 for r in training["success"].values())
    assert 0 < training["train_s"] <= training["wall_s"] <= result["wall_s"]
    assert "onestep_flow 2x32 NFE 1, cache off" in capsys.readouterr().out
