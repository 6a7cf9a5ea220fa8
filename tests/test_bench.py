"""The benchmark scripts run end to end on a tiny model and report what they promise."""

from __future__ import annotations

import json
import math

import pytest
import torch

from lerobot_onestep.bench import all_finite, param_count, random_observation, resolve_sizes
from lerobot_onestep.bench.diagnostics import expert_chunks, run_diagnostics
from lerobot_onestep.bench.latency import (
    act_inference_params,
    CAMERA_KEYS,
    build_act,
    build_camera_policies,
    build_diffusion,
    build_onestep,
    diffusion_down_dims,
    ditx_calls_per_chunk,
    match_act_width,
    match_diffusion_width,
    observation_features,
    run_latency,
)
from lerobot_onestep.bench.objective_cost import run_objective_cost
from lerobot_onestep.configuration_onestep_flow import PAPER_LR

from conftest import TINY_MODEL

TINY_DIFFUSION = (8, 16, 32)
TINY_ACT = 16


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny models at batch 1 run fastest on one thread, and a second thread thrashes when other
    processes share the two cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_resolve_sizes_names_and_overrides():
    assert resolve_sizes(("cpu",)) == {"cpu": {"n_layers": 4, "n_heads": 4, "dim_model": 256}}
    assert resolve_sizes({"tiny": TINY_MODEL}) == {"tiny": TINY_MODEL}
    try:
        resolve_sizes(("huge",))
    except ValueError as err:
        assert "huge" in str(err)
    else:
        raise AssertionError("an unknown size name must raise")


def test_objective_cost_times_each_objective_against_flow_matching(tmp_path):
    path = tmp_path / "objective_cost.json"
    result = run_objective_cost(
        sizes={"tiny": TINY_MODEL}, batch_size=8, steps=2, warmup=1, json_path=path, verbose=False
    )
    entry = result["sizes"]["tiny"]
    assert list(entry["ms_per_step"]) == ["default", "paper", "flow_matching"]
    for objective, ms in entry["ms_per_step"].items():
        assert math.isfinite(ms) and ms > 0
        assert len(entry["ms_samples"][objective]) == 2
        assert entry["ratio_over_flow_matching"][objective] == ms / entry["ms_per_step"]["flow_matching"]
    assert entry["target_met"] == (entry["ratio_over_flow_matching"]["default"] <= 2.0)
    assert result["target"] == "default/flow_matching <= 2.0" and result["target_met"] == entry["target_met"]
    assert entry["params"] > 0 and entry["batch_size"] == 8
    calls = {objective: b["teacher_ditx_calls"] for objective, b in entry["breakdown_ms"].items()}
    # The paper's RCAF: 1 long-span + recursive_steps (2) teacher calls; the default's distillation target:
    # 1 anchor + 9 tail calls (its 10-step Euler sampler); flow matching has no teacher.
    assert calls == {"default": 10, "paper": 3, "flow_matching": 0}
    # Every objective makes one batched student call.
    assert {b["student_ditx_calls"] for b in entry["breakdown_ms"].values()} == {1}
    # The default's energy draws and teacher calls cost more network FLOPs than the paper's objective.
    flops = entry["flop_ratio_over_flow_matching"]
    assert flops["flow_matching"] == 1.0 < flops["paper"] < flops["default"]
    assert {"platform", "torch", "torch_threads"} <= set(result["machine"])
    assert json.loads(path.read_text())["sizes"]["tiny"]["ms_per_step"] == entry["ms_per_step"]


def test_objective_cost_with_camera_runs():
    result = run_objective_cost(sizes={"tiny": TINY_MODEL}, batch_size=4, steps=1, warmup=0, image=True, verbose=False)
    assert result["features"]["camera"] == "84x84"
    assert all(ms > 0 for ms in result["sizes"]["tiny"]["ms_per_step"].values())


def test_nfe_n_makes_exactly_n_ditx_calls_on_the_ema_model():
    features = observation_features()
    policy = build_onestep(TINY_MODEL, features)
    observation = random_observation(features, 1, policy.config.n_obs_steps, torch.Generator().manual_seed(0))
    for nfe in (1, 2, 3, 10):
        assert ditx_calls_per_chunk(policy, observation, nfe) == {"student": 0, "ema": nfe}


def test_diffusion_width_matching_finds_an_exact_count():
    features = observation_features()
    target = param_count(build_diffusion(features, diffusion_down_dims(16)))
    down_dims, count = match_diffusion_width(target, features)
    assert down_dims == (16, 32, 64) and count == target


def test_act_width_matching_finds_an_exact_count_and_its_vae_is_idle_at_inference():
    features = observation_features()
    act = build_act(features, 24)
    target = param_count(act)
    assert match_act_width(target, features) == (24, target)
    assert act.config.n_obs_steps == 1 and (act.config.chunk_size, act.config.n_action_steps) == (16, 8)
    assert 0 < act_inference_params(act) < target
    calls = []
    act.model.vae_encoder.register_forward_hook(lambda *_: calls.append("vae"))
    act.model.decoder.register_forward_hook(lambda *_: calls.append("decoder"))
    observation = {k: v[:, -1] for k, v in random_observation(features, 1, 1, torch.Generator().manual_seed(0)).items()}
    with torch.no_grad():
        assert act.predict_action_chunk(observation).shape == (1, 16, 4)
    assert calls == ["decoder"]  # one forward pass, the VAE encoder idle


def test_latency_json_schema_and_call_counts(tmp_path, capsys):
    path = tmp_path / "latency.json"
    run_latency(
        quick=True,
        json_path=str(path),
        sizes={"cpu": TINY_MODEL, "paper": TINY_MODEL},
        diffusion_down_dims_override=TINY_DIFFUSION,
        act_dim_model_override=TINY_ACT,
        repeats={"cpu": (1, 2), "paper": (0, 1), "matmul": (0, 1)},
    )
    result = json.loads(path.read_text())
    assert set(result) >= {
        "machine", "onestep_flow", "diffusion", "act", "matmul_flops_per_s", "roofline_fraction", "ratios", "targets"
    }
    assert (result["precision"], result["compile"], result["machine"]["device"]) == ("fp32", False, "cpu")
    for size in ("cpu", "paper"):
        entry = result["onestep_flow"][size]
        for nfe in ("1", "2", "4", "10"):
            assert entry[nfe] > 0
            assert entry["flops_per_chunk"][nfe] > 0
            assert entry["ditx_calls"][nfe] == {"student": 0, "ema": int(nfe)}
        assert entry["params"] > 0
        # FLOPs grow with the number of DiTX calls; the encoder runs once per chunk.
        assert entry["flops_per_chunk"]["10"] > entry["flops_per_chunk"]["1"]
    assert {"ddpm100", "ddim10", "params"} <= set(result["diffusion"])
    act = result["act"]
    assert act["ms"] > 0 and act["flops_per_chunk"] > 0 and act["dim_model"] == TINY_ACT
    assert 0 < act["params_at_inference"] < act["params"] and act["chunk_size"] == 16
    assert set(result["ratios"]) == {
        "nfe1_over_nfe10", "onestep_over_diffusion100", "onestep_over_diffusion10", "onestep_over_act"
    }
    assert result["ratios"]["onestep_over_act"] == result["onestep_flow"]["cpu"]["1"] / act["ms"]
    assert f"act (dim {TINY_ACT})" in capsys.readouterr().out  # in the printed table
    assert set(result["targets"]) == {"nfe1_over_nfe10<=0.15", "onestep_over_diffusion100<=0.05"}
    assert all(isinstance(v, bool) for v in result["targets"].values())
    assert result["ditx_calls_ok"] is True
    assert result["matmul_flops_per_s"] > 0 and 0 < result["roofline_fraction"]
    assert all_finite(result)


def test_latency_times_the_success_tables_diffusion_beside_the_matched_one(capsys):
    from lerobot_onestep.bench.latency import main

    result = run_latency(
        quick=True, sizes={"cpu": TINY_MODEL}, diffusion_down_dims_override=TINY_DIFFUSION,
        act_dim_model_override=TINY_ACT, diffusion_win_width=16, repeats={"cpu": (0, 1), "matmul": (0, 1)},
    )
    win = result["diffusion_win"]
    assert win["down_dims"] == [16, 32, 64] and list(result["diffusion"]["down_dims"]) == list(TINY_DIFFUSION)
    assert win["ddim10"] > 0 and win["ddpm100"] > win["ddim10"] and win["params"] > 0
    assert result["ratios"]["onestep_over_diffusion_win10"] == result["onestep_flow"]["cpu"]["1"] / win["ddim10"]
    # The ratio targets stay against the matched diffusion.
    assert set(result["targets"]) == {"nfe1_over_nfe10<=0.15", "onestep_over_diffusion100<=0.05"}
    assert "the success tables' diffusion_win" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--diffusion-win", "wide"])


def test_latency_runs_under_bf16_autocast_and_refuses_an_unknown_precision():
    kwargs = {
        "quick": True, "sizes": {"cpu": TINY_MODEL}, "diffusion_down_dims_override": TINY_DIFFUSION,
        "act_dim_model_override": TINY_ACT, "repeats": {"cpu": (0, 1), "matmul": (0, 1)}, "verbose": False,
    }
    result = run_latency(precision="bf16", **kwargs)
    assert result["precision"] == "bf16" and result["act"]["ms"] > 0 and result["diffusion"]["ddim10"] > 0
    with pytest.raises(ValueError, match="precision='fp16'"):
        run_latency(precision="fp16", **kwargs)


def test_latency_camera_row_times_both_so101_camera_policies_at_bench_size(tmp_path, capsys):
    from lerobot_onestep.bench.latency import main

    path = tmp_path / "latency_camera.json"
    assert main(["--camera", "--quick", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "camera row" in out and "diffusion" not in out  # --camera times the camera row only
    result = json.loads(path.read_text())
    observation = result["observation"]
    assert (observation["state_dim"], observation["action_dim"], observation["n_obs_steps"]) == (6, 6, 1)
    assert observation["cameras"] == list(CAMERA_KEYS) and observation["image_shape"] == [3, 64, 64]
    onestep, act = result["onestep_flow"], result["act"]
    for ms in (onestep["1"], onestep["10"], act["ms"]):
        assert math.isfinite(ms) and ms > 0
    assert result["repeats"] == {"warmup": 1, "timed": 3}
    assert onestep["ditx_calls"] == {"1": {"student": 0, "ema": 1}, "10": {"student": 0, "ema": 10}}
    assert result["ditx_calls_ok"] is True
    # The bench size of sim.methods.SIZES / ACT_SIZES, each with a ResNet-18 over both cameras.
    assert onestep["model"] == {"n_layers": 4, "dim_model": 128, "n_heads": 4}
    assert (act["dim_model"], act["dim_feedforward"], act["chunk_size"], act["n_action_steps"]) == (104, 650, 16, 8)
    for entry in (onestep, act):
        assert entry["image_features"] == list(CAMERA_KEYS) and entry["vision_backbone"] == "resnet18"
        assert 0 < entry["image_encoder_params"] < entry["params"]
    assert onestep["flops_per_chunk"]["10"] > onestep["flops_per_chunk"]["1"] > 0 and act["flops_per_chunk"] > 0
    # A pixel training step of each at the camera harness's batch, the default objective for onestep_flow.
    assert result["training"]["batch_size"] == 32 and result["training"]["repeats"] == {"warmup": 0, "timed": 1}
    assert onestep["objective"] == "default"
    assert onestep["training_step_ms"] > 0 and act["training_step_ms"] > 0
    assert "training step, batch 32" in out
    assert result["ratios"] == {
        "onestep_nfe1_over_act": onestep["1"] / act["ms"], "nfe10_over_nfe1": onestep["10"] / onestep["1"],
        "training_step_onestep_over_act": onestep["training_step_ms"] / act["training_step_ms"],
    }
    assert all_finite(result)


def test_latency_camera_row_times_onestep_flow_with_the_spatial_softmax_encoder(tmp_path):
    from lerobot_onestep.bench.latency import main

    path = tmp_path / "latency_camera_spatial_softmax.json"
    assert main(["--camera", "--quick", "--vision-backbone", "spatial_softmax", "--json", str(path)]) == 0
    result = json.loads(path.read_text())
    onestep, act = result["onestep_flow"], result["act"]
    assert onestep["vision_backbone"] == "spatial_softmax" and act["vision_backbone"] == "resnet18"
    # Two cameras through one shared small CNN: a small share of ACT's ResNet-18.
    assert 0 < onestep["image_encoder_params"] * 20 < act["image_encoder_params"]
    assert onestep["training_step_ms"] > 0 and math.isfinite(result["ratios"]["onestep_nfe1_over_act"])


def test_camera_row_policies_encode_both_cameras_once_per_chunk():
    onestep, act = build_camera_policies()
    for config in (onestep.config, act.config):
        assert list(config.image_features) == list(CAMERA_KEYS)
        assert config.robot_state_feature.shape == (6,) and config.action_feature.shape == (6,)
        assert config.pretrained_backbone_weights is None
    assert onestep.config.n_obs_steps == 1 and act.config.n_obs_steps == 1
    observation = random_observation({"input_features": onestep.config.input_features}, 1, 1,
                                     torch.Generator().manual_seed(0))
    calls = []
    for encoder in (*onestep.model.encoder.image_encoders, *onestep.ema_model.encoder.image_encoders):
        encoder.register_forward_hook(lambda *_: calls.append("onestep"))
    act.model.backbone.register_forward_hook(lambda *_: calls.append("act"))
    onestep.config.num_inference_steps = 10
    with torch.no_grad():
        assert onestep.predict_action_chunk(observation).shape == (1, 8, 6)
        assert act.predict_action_chunk({k: v[:, -1] for k, v in observation.items()}).shape == (1, 16, 6)
    # The shared ResNet runs once per camera per chunk, whatever the NFE.
    assert calls == ["onestep", "onestep", "act", "act"]


def test_synthetic_task_has_two_modes_with_a_shared_start_and_goal():
    state = torch.tensor([[-0.5, -0.5, 0.5, 0.3]])
    plus, minus = expert_chunks(state, torch.tensor([1.0])), expert_chunks(state, torch.tensor([-1.0]))
    assert plus.shape == (1, 16, 2)
    torch.testing.assert_close(plus[:, [0, -1]], minus[:, [0, -1]])
    assert (plus[:, 8] - minus[:, 8]).norm() > 0.5


def test_diagnostics_writes_a_png_and_a_summary(tmp_path):
    png, path = tmp_path / "diag.png", tmp_path / "diag.json"
    result = run_diagnostics(steps=5, out=str(png), json_path=str(path), batch_size=8, model=TINY_MODEL, verbose=False)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads(path.read_text())["summary"]
    # The paper's objective: RCAF's residual form logs xi (the default's direct form has none).
    for key in ("loss_total", "loss_flow", "loss_rcaf", "loss_dtfc", "spec_rel_err_low", "spec_rel_err_high",
                "rcaf_xi_max", "cfm_hinge_active_frac", "cfm_l_neg_mean"):
        assert math.isfinite(summary[key]["first10"]) and math.isfinite(summary[key]["last10"])
    assert "loss_energy" not in summary
    assert result["checks"]["all_finite"]
    # It trains at the paper's learning rate, not the size rule's 5e-4 for this small model.
    assert result["config"]["optimizer_lr"] == PAPER_LR
    assert 0 < summary["lr"]["first10"] <= PAPER_LR


def test_train_command_names_one_device_and_the_device_is_checked(monkeypatch, tmp_path):
    from lerobot_onestep.sim.benchmark import _same_run
    from lerobot_onestep.sim.train import check_device, lerobot_train_command

    data, run = tmp_path / "data" / "push-v3", tmp_path / "train" / "fm"
    flags = ["--policy.type=onestep_flow"]
    for device in ("cpu", "cuda:0"):
        command = lerobot_train_command(data, run, flags, steps=30, batch_size=8, device=device)
        assert [c for c in command if c.startswith("--policy.device=")] == [f"--policy.device={device}"]
    run.mkdir(parents=True)
    command = lerobot_train_command(data, run, flags, steps=30, batch_size=8, save_freq=10)
    run.with_name("fm.log").write_text(" ".join(command) + "\n")
    assert _same_run(run, data, flags, 30, 8, 10) and not _same_run(run, data, flags, 30, 8, 10, device="cuda")

    assert check_device("cpu") == "cpu"
    for bad in ("gpu", "cuda:x", "CUDA", ""):
        with pytest.raises(ValueError, match="expected 'cpu', 'cuda' or 'cuda:N'"):
            check_device(bad)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="CUDA is not available"):
        check_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert check_device("cuda") == "cuda" and check_device("cuda:1") == "cuda:1"
    with pytest.raises(ValueError, match="2 CUDA device"):
        check_device("cuda:2")


def test_same_run_ignores_the_data_loader_workers_only(tmp_path):
    from lerobot_onestep.sim.benchmark import _same_run
    from lerobot_onestep.sim.train import lerobot_train_command

    data, run = tmp_path / "data" / "pointmass-bimodal", tmp_path / "train" / "fm"
    # A flag with spaces in it, as the diffusion and ACT methods' normalization_mapping.
    flags = ["--policy.type=onestep_flow", "--policy.normalization_mapping={STATE: MIN_MAX, ACTION: MIN_MAX}"]
    run.mkdir(parents=True)
    for workers in (0, 1):
        command = lerobot_train_command(data, run, flags, steps=30, batch_size=8, save_freq=10, num_workers=workers)
        run.with_name("fm.log").write_text(" ".join(command) + "\nstep:10 ...\n")
        assert _same_run(run, data, flags, 30, 8, 10)
        assert not _same_run(run, data, flags, 40, 8, 10)
        assert not _same_run(run, data, flags[:1], 30, 8, 10)


def test_camera_row_training_step_trains_both_policies():
    from lerobot_onestep.bench.latency import camera_training_batches, training_step_fn

    onestep, act = build_camera_policies()
    onestep_batch, act_batch = camera_training_batches(onestep, act, batch_size=2)
    assert onestep_batch["observation.images.front"].shape == (2, 1, 3, 64, 64)
    assert act_batch["observation.images.front"].shape == (2, 3, 64, 64)
    assert torch.equal(act_batch["observation.images.wrist"], onestep_batch["observation.images.wrist"][:, 0])
    for policy, batch in ((onestep, onestep_batch), (act, act_batch)):
        before = [p.detach().clone() for p in policy.parameters() if p.requires_grad]
        loss = training_step_fn(policy, batch, torch.device("cpu"))()
        assert torch.isfinite(loss)
        after = [p for p in policy.parameters() if p.requires_grad]
        assert any(not torch.equal(b, a) for b, a in zip(before, after, strict=True))
