"""The `lerobot-onestep` CLI: argument handling, method names, and the demo run end to end."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

from conftest import lerobot_cli, run_cli

from lerobot_onestep.cli import build_parser, main
from lerobot_onestep.sim.methods import (
    ACT_LR,
    ACT_SIZES,
    METHODS,
    PLAIN_FM_FLAGS,
    SIZES,
    resolve_method,
    short_run_flags,
)

TINY_POLICY_ARGS = [
    "--policy-arg=--policy.n_layers=2",
    "--policy-arg=--policy.dim_model=32",
    "--policy-arg=--policy.n_heads=2",
    "--policy-arg=--policy.timestep_embed_dim=16",
]


def test_methods_map_to_lerobot_train_flags_and_nfe():
    fm10, fm1 = resolve_method("fm10"), resolve_method("fm1")
    assert fm10.run == fm1.run  # trained once, evaluated at 10 and at 1 NFE
    assert (fm10.num_inference_steps, fm1.num_inference_steps) == (10, 1)
    assert set(PLAIN_FM_FLAGS) <= set(fm10.train_flags)

    # The default carries no objective flag and no learning rate: the config's defaults are the recipe.
    onestep = resolve_method("onestep_flow")
    assert onestep.num_inference_steps == 1
    assert not any(f.startswith(("--policy.use_", "--policy.objective", "--policy.optimizer_lr")) for f in onestep.train_flags)

    maniflow = resolve_method("maniflow")
    assert {"--policy.objective=maniflow", "--policy.use_dtfc=false", "--policy.use_cfm=false"} <= set(
        maniflow.train_flags
    )
    assert "--policy.objective=paper" in resolve_method("onestep_flow_paper").train_flags

    ddim = resolve_method("diffusion_ddim10")
    assert "--policy.type=diffusion" in ddim.train_flags and ddim.num_inference_steps == 10
    assert {"--policy.noise_scheduler_type=DDIM", "--policy.horizon=16", "--policy.n_action_steps=8"} <= set(
        ddim.train_flags
    )
    assert resolve_method("onestep_flow@4").num_inference_steps == 4


def test_the_bench_offers_ten_methods_and_refuses_the_removed_grammar():
    assert len(METHODS) <= 10
    for name in METHODS:
        resolve_method(name.replace("N", "10"))
    for removed in ("onestep_flow_distill_w500_l1", "onestep_flow_freeze50", "onestep_flow_meanflow", "+dtfc", "-cfm",
                    "onestep_flow~0", "onestep_flow:student", "diffusion_win64_ddim10", "onestep_flow_flowmap"):
        with pytest.raises(ValueError, match="Unknown benchmark method"):
            resolve_method(removed)


def test_bench_success_help_fits_one_screen_and_carries_no_history(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    with pytest.raises(SystemExit):
        main(["bench", "success", "--help"])
    text = capsys.readouterr().out
    assert len(text.splitlines()) <= 60, len(text.splitlines())
    assert "2026" not in text and "since" not in text
    for name in METHODS:
        assert name in text


def test_bench_success_defaults_are_the_headline_harness():
    args = build_parser().parse_args(["bench", "success"])
    assert (args.size, args.batch_size, args.eval_batch_size, args.episodes, args.demos) == ("bench", 32, 10, 50, 30)
    assert (args.steps, args.methods, args.seeds, args.tasks) == (3000, "onestep_flow,act", "1000", ["push-v3"])


def test_sizes_swap_the_model_flags_and_keep_the_rest():
    cpu, bench = resolve_method("maniflow", "cpu"), resolve_method("maniflow")
    assert "--policy.dim_model=256" in cpu.train_flags and "--policy.dim_model=128" in bench.train_flags
    assert [f for f in cpu.train_flags if "dim_model" not in f] == [f for f in bench.train_flags if "dim_model" not in f]
    assert "--policy.down_dims=[40,80,160]" in resolve_method("diffusion_ddim10", "bench").train_flags
    with pytest.raises(ValueError, match="size 'huge'"):
        resolve_method("fm1", "huge")


def test_paper_recipe_parses_into_the_papers_objective():
    paper = policy_config(resolve_method("onestep_flow_paper", "curve"))
    assert paper.objective == "paper" and paper.recipe.anchor == "data" and paper.tail_steps == 2
    default = policy_config(resolve_method("onestep_flow", "curve"))
    assert default.objective == "default" and default.peak_lr == 5e-4  # 64 wide: the size rule


def test_runs_scale_the_dtfc_curriculum_and_inject_no_learning_rate():
    assert short_run_flags(resolve_method("fm1"), 1000) == ("--policy.freq_warmup_steps=200",)
    assert short_run_flags(resolve_method("onestep_flow"), 100_000) == ("--policy.freq_warmup_steps=20000",)
    assert short_run_flags(resolve_method("diffusion_ddim10"), 1000) == ("--policy.scheduler_warmup_steps=50",)
    assert short_run_flags(resolve_method("act"), 1000) == ()


def policy_config(method):
    """The policy config lerobot-train's parser (draccus) builds from a method's --policy.* flags."""
    import draccus
    import lerobot.policies  # noqa: F401  (registers LeRobot's own policy configs)
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_onestep  # noqa: F401  (registers onestep_flow)

    args = [f.replace("--policy.", "--", 1) for f in method.train_flags if not f.startswith("--policy.type=")]
    return draccus.parse(PreTrainedConfig.get_choice_class(method.policy_type), args=args)


def with_features(config, state_dim=4, env_state_dim=17, action_dim=4):
    """`config` on CPU with the features of a Meta-World state dataset as the benchmark records it."""
    from lerobot_onestep.bench import vector_features

    features = vector_features(state_dim, action_dim, env_state_dim=env_state_dim)
    config.input_features, config.output_features = features["input_features"], features["output_features"]
    config.device = "cpu"
    return config


def test_act_methods_take_onestep_flows_chunking_or_acts_own_and_one_nfe():
    from lerobot.configs.types import NormalizationMode

    act, default = resolve_method("act", "bench"), resolve_method("act_default", "bench")
    assert act.policy_type == default.policy_type == "act" and act.run != default.run
    assert act.num_inference_steps == default.num_inference_steps == 1
    config, default_config = policy_config(act), policy_config(default)
    assert (config.chunk_size, config.n_action_steps, config.n_obs_steps) == (16, 8, 1)
    assert (default_config.chunk_size, default_config.n_action_steps) == (100, 100)  # ACT's defaults
    for c in (config, default_config):
        assert c.dim_model == 104 and c.dim_feedforward == 650 and not c.push_to_hub
        assert c.pretrained_backbone_weights is None  # no ImageNet download; trained from scratch like the rest
        # LeRobot's ACT would leave the environment state unnormalised.
        assert c.normalization_mapping["ENV"] == NormalizationMode.MEAN_STD
    assert policy_config(resolve_method("act", "curve")).dim_model == 40
    with pytest.raises(ValueError, match="one forward pass"):
        resolve_method("act@10")
    # ACT's tuned constant rate is part of the method, at every run length.
    assert (config.optimizer_lr, config.optimizer_lr_backbone) == (ACT_LR, ACT_LR) == (1e-4, 1e-4)


@pytest.mark.parametrize("size", sorted(SIZES))
def test_act_has_about_the_parameters_of_onestep_flows_ditx_at_each_size(size):
    from lerobot.policies.act.modeling_act import ACTPolicy

    from lerobot_onestep.bench import param_count
    from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

    assert set(ACT_SIZES) == set(SIZES)
    act = param_count(ACTPolicy(with_features(policy_config(resolve_method("act", size)))))
    onestep_config = with_features(policy_config(resolve_method("onestep_flow", size)))
    ditx = param_count(OneStepFlowPolicy(onestep_config).model)
    assert abs(act / ditx - 1) <= 0.05, (size, act, ditx)


def test_winning_diffusion_keeps_its_unet_at_every_size_and_names_its_sampler():
    from lerobot.configs.types import NormalizationMode

    ddim, ddpm = resolve_method("diffusion_win_ddim10", "curve"), resolve_method("diffusion_win_ddpm100", "curve")
    assert (ddim.num_inference_steps, ddpm.num_inference_steps) == (10, 100)
    # Training does not depend on the sampler: one run, saved with DDIM; evaluation sets the scheduler.
    assert ddim.run == ddpm.run == resolve_method("diffusion_win_ddim5").run == "diffusion_win128"
    assert (dict(ddim.eval_config), dict(ddpm.eval_config)) == (
        {"noise_scheduler_type": "DDIM"}, {"noise_scheduler_type": "DDPM"}
    )
    assert ddim.train_flags == ddpm.train_flags
    for method in (ddim, ddpm):
        config = policy_config(method)
        assert config.down_dims == (128, 256, 512) and config.noise_scheduler_type == "DDIM"
        assert (config.horizon, config.n_action_steps, config.n_obs_steps) == (16, 8, 2)
        assert config.normalization_mapping["ENV"] == NormalizationMode.MIN_MAX  # as onestep_flow's
        assert not config.push_to_hub
    # The matched-size latency baseline is unchanged.
    assert "--policy.down_dims=[40,80,160]" in resolve_method("diffusion_ddim10", "bench").train_flags
    assert short_run_flags(ddim, 1000) == ("--policy.scheduler_warmup_steps=50",)


@pytest.mark.parametrize(("name", "scheduler_class", "unet_calls"), [
    ("diffusion_win_ddim10", "DDIMScheduler", 10), ("diffusion_win_ddpm100", "DDPMScheduler", 100)
])
def test_winning_diffusion_samples_with_the_scheduler_and_steps_its_name_says(name, scheduler_class, unet_calls):
    """What evaluate_policy builds: the checkpoint's config with the method's NFE and scheduler set."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    method = resolve_method(name)
    config = with_features(policy_config(method))
    config.num_inference_steps = method.num_inference_steps
    for field, value in method.eval_config:
        setattr(config, field, value)
    policy = DiffusionPolicy(config).eval()
    assert type(policy.diffusion.noise_scheduler).__name__ == scheduler_class
    calls = []
    policy.diffusion.unet.register_forward_hook(lambda *_: calls.append(1))
    g = torch.Generator().manual_seed(0)
    observation = {key: torch.randn(1, 2, *ft.shape, generator=g) for key, ft in config.input_features.items()}
    with torch.no_grad():
        chunk = policy.predict_action_chunk(observation)
    assert chunk.shape == (1, 8, 4) and len(calls) == unet_calls


def test_diffusion_training_loss_does_not_depend_on_the_sampler():
    """Why one run serves the DDIM and the DDPM rows: both schedulers add noise alike."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    losses = []
    for scheduler in ("DDIM", "DDPM"):
        config = with_features(policy_config(resolve_method("diffusion_win_ddim10")))
        config.noise_scheduler_type = scheduler
        torch.manual_seed(0)
        policy = DiffusionPolicy(config)
        g = torch.Generator().manual_seed(1)
        batch = {key: torch.randn(3, 2, *ft.shape, generator=g) for key, ft in config.input_features.items()}
        batch["action"] = torch.randn(3, 16, 4, generator=g)
        batch["action_is_pad"] = torch.zeros(3, 16, dtype=torch.bool)
        torch.manual_seed(2)
        losses.append(policy.forward(batch)[0])
    assert torch.equal(losses[0], losses[1])


def test_evaluation_refuses_act_more_than_its_one_forward_pass(tmp_path):
    from lerobot.policies.act.configuration_act import ACTConfig

    from lerobot_onestep.sim.evaluate import evaluate_policy

    with_features(ACTConfig(pretrained_backbone_weights=None)).save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="num_inference_steps=10"):
        evaluate_policy(tmp_path, "reach-v3", 1, num_inference_steps=10)


def test_evaluation_refuses_a_config_override_the_checkpoint_does_not_have(tmp_path):
    from lerobot_onestep.sim.evaluate import evaluate_policy

    with_features(policy_config(resolve_method("diffusion_win_ddim10"))).save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="noise_sheduler_type"):
        evaluate_policy(tmp_path, "reach-v3", 1, config_overrides={"noise_sheduler_type": "DDPM"})


@pytest.mark.parametrize("name", ["bogus", "fm", "onestep_flow@x", "fm0", "-bogus"])
def test_unknown_methods_are_refused(name):
    with pytest.raises(ValueError, match="ethod"):
        resolve_method(name)


def test_bench_success_rejects_unknown_methods_before_doing_work(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "success", "--methods", "onestep_flow,bogus", "--out", "unused"])
    assert "bogus" in capsys.readouterr().err


def test_bench_success_rejects_a_final_only_method_it_does_not_run(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "success", "--methods", "fm1", "--final-only", "fm10", "--out", "unused"])
    assert "--final-only names ['fm10']" in capsys.readouterr().err


def test_demo_arguments():
    args = build_parser().parse_args(["demo", "--fast", "--steps", "7", "--policy-arg=--policy.n_layers=2"])
    assert args.fast and args.steps == 7 and args.episodes_train is None
    assert args.policy_arg == ["--policy.n_layers=2"] and args.out == "outputs/demo"


def test_demo_runs_the_measured_budget(monkeypatch):
    """`lerobot-onestep demo` hands run_demo the budget its docs quote (1,500 steps on 60 demonstrations,
    50 evaluation episodes; --fast 200 / 10 / 10), and an explicit flag wins."""
    from lerobot_onestep import cli
    from lerobot_onestep.sim import benchmark

    seen = []
    monkeypatch.setattr(benchmark, "run_demo", lambda out, **kwargs: seen.append(kwargs))
    for argv in (["demo"], ["demo", "--fast"], ["demo", "--steps", "9"]):
        assert cli.main(argv) in (0, None)
    budgets = [(k["steps"], k["episodes_train"], k["episodes_eval"]) for k in seen]
    assert budgets == [(1500, 60, 50), (200, 10, 10), (9, 60, 50)]


def test_bench_latency_delegates_to_the_latency_module(monkeypatch, tmp_path):
    import lerobot_onestep.bench.latency as latency

    calls = []
    monkeypatch.setattr(latency, "run_latency", lambda **kwargs: calls.append(kwargs) or {})
    assert main(["bench", "latency", "--quick", "--json", str(tmp_path / "lat.json")]) == 0
    assert calls == [{"quick": True, "json_path": str(tmp_path / "lat.json")}]


# Wilson 95% bounds of k successes in n = 2 episodes, worked by hand with z = 1.96:
# (k/n + z^2/2n -/+ z sqrt(k/n (1 - k/n) / n + z^2/4n^2)) / (1 + z^2/n).
WILSON_95_OF_TWO = {0: (0.0, 0.65763), 1: (0.09453, 0.90547), 2: (0.34237, 1.0)}


@pytest.mark.slow
def test_demo_runs_end_to_end_and_lerobot_eval_accepts_the_env(tmp_path):
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--steps", "4", "--episodes-train", "3", "--episodes-eval", "2"]
    args += ["--episode-length", "30", "--batch-size", "8", *TINY_POLICY_ARGS]
    run_cli([lerobot_cli("lerobot-onestep"), *args], cwd=tmp_path)

    results = json.loads((out / "results.json").read_text())
    rows = results["results"]
    assert [r["num_inference_steps"] for r in rows] == [1, 10]
    for row in rows:
        assert row["n_episodes"] == 2 and 0.0 <= row["success_rate"] <= 1.0
        assert row["success_ci95"] == pytest.approx(WILSON_95_OF_TWO[row["successes"]], abs=1e-4)
        assert row["median_chunk_latency_ms"] > 0
        assert not {e["seed"] for e in row["per_episode"]} & set(results["demo_seeds"])
    assert (out / "success.png").stat().st_size > 0
    assert "| onestep_flow@1 " in (out / "results.md").read_text()
    assert not Path(results["checkpoint"]).is_absolute()  # relative to --out

    # The same checkpoint through LeRobot's own lerobot-eval and our registered env type.
    eval_dir = tmp_path / "eval"
    shim = "import lerobot_onestep.sim; from lerobot.scripts.lerobot_eval import main; main()"
    run_cli(
        [
            sys.executable,
            "-c",
            shim,
            f"--policy.path={out / results['checkpoint']}",
            "--env.type=onestep_metaworld",
            "--env.task=reach-v3",
            "--env.episode_length=20",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            # lerobot-eval's only switch against rendering videos (it breaks beyond one batch of episodes).
            "--eval.recording=true",
            f"--output_dir={eval_dir}",
        ],
        cwd=tmp_path,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


def test_bench_success_rejects_unknown_tasks_before_doing_work(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "success", "--tasks", "push-v3", "nope-task", "--out", "unused"])
    assert "nope-task" in capsys.readouterr().err


def tiny_point_mass_bench(tmp_path, name: str, methods: str, size: str, extra: tuple[str, ...] = ()) -> tuple:
    """`lerobot-onestep bench success` on the point mass at a tiny budget (3 steps, 2 episodes, 4 demos,
    batch 8); returns its output directory and its result rows."""
    out = tmp_path / name
    args = ["bench", "success", "--tasks", "pointmass-bimodal", "--methods", methods]
    args += ["--steps", "3", "--episodes", "2", "--demos", "4", "--batch-size", "8", "--size", size]
    args += ["--out", str(out), *extra]
    run_cli([lerobot_cli("lerobot-onestep"), *args], cwd=tmp_path)
    return out, json.loads((out / "results.json").read_text())["results"]


@pytest.mark.slow
def test_multimodal_track_end_to_end_on_a_tiny_budget(tmp_path):
    """bench success on the point mass (routes, mode commitment, jerk), then bench figures from it."""
    out, rows = tiny_point_mass_bench(tmp_path, "pm", "onestep_flow,diffusion_ddim2", "bench")
    assert [r["method"] for r in rows] == ["onestep_flow", "diffusion_ddim2"]
    for row in rows:
        assert row["n_episodes"] == 2 and set(row["route_counts"]) <= {"left", "right", "blend"}
        assert sum(row["route_counts"].values()) == 2 and 0.0 <= row["mode_commitment"] <= 1.0
        assert all(len(e["states"]) == e["length"] for e in row["per_episode"])
    assert "mode commitment" in (out / "results.md").read_text()

    figures = tmp_path / "figures"
    run_cli([lerobot_cli("lerobot-onestep"), "bench", "figures", "--bench", str(out), "--out", str(figures)], cwd=tmp_path)
    for name in ("rollouts.png", "flows.png", "spectrum.png", "results.md"):
        assert (figures / name).stat().st_size > 0
    summary = json.loads((figures / "figures.json").read_text())
    assert set(summary["spectra"]) == {"onestep_flow", "diffusion_ddim2"} and len(summary["expert_spectrum"]) == 16


@pytest.mark.slow
def test_act_trains_and_evaluates_through_the_benchmark(tmp_path):
    """ACT (onestep_flow's chunking and ACT's own) through lerobot-train and evaluate_policy at 1 NFE."""
    out, rows = tiny_point_mass_bench(tmp_path, "act", "act,act_default", "curve")
    assert [r["method"] for r in rows] == ["act", "act_default"]
    for row in rows:
        assert row["policy_type"] == "act" and row["num_inference_steps"] == 1
        assert row["n_episodes"] == 2 and sum(row["route_counts"].values()) == 2
        assert row["n_chunks"] > 0 and row["median_chunk_latency_ms"] > 0
    config = json.loads((out / "train/pointmass-bimodal/act/checkpoints/last/pretrained_model/config.json").read_text())
    assert (config["chunk_size"], config["n_action_steps"], config["dim_model"]) == (16, 8, 40)
    # An episode of the point mass outlasts a chunk: ACT predicted more than one.
    assert rows[0]["n_chunks"] > rows[0]["n_episodes"]


@pytest.mark.slow
def test_winning_diffusion_trains_and_evaluates_with_both_samplers(tmp_path):
    # A narrow U-Net through --train-arg (a later flag wins), so the test stays quick.
    small = ("--train-arg=--policy.down_dims=[16,32,64]",)
    out, rows = tiny_point_mass_bench(tmp_path, "win", "diffusion_win_ddim2,diffusion_win_ddpm3", "curve", small)
    assert [(r["method"], r["num_inference_steps"]) for r in rows] == [
        ("diffusion_win_ddim2", 2), ("diffusion_win_ddpm3", 3)
    ]
    # One training run, sampled with each scheduler.
    assert sorted(p.name for p in (out / "train/pointmass-bimodal").iterdir() if p.is_dir()) == ["diffusion_win128"]
    assert [r["config_overrides"] for r in rows] == [{"noise_scheduler_type": "DDIM"}, {"noise_scheduler_type": "DDPM"}]
    path = out / "train/pointmass-bimodal/diffusion_win128/checkpoints/last/pretrained_model/config.json"
    config = json.loads(path.read_text())
    assert config["noise_scheduler_type"] == "DDIM" and config["down_dims"] == [16, 32, 64]
    assert config["normalization_mapping"]["ENV"] == "MIN_MAX"


def test_resumed_benchmark_reuses_finished_runs_and_evaluations(monkeypatch, tmp_path, capsys):
    import lerobot_onestep.sim.benchmark as benchmark

    calls = {"train": [], "eval": []}

    def fake_train(data_root, run_dir, flags, *, steps, batch_size, save_freq, stop_at, resume, seed, device):
        checkpoint = run_dir / "checkpoints" / f"{stop_at:06d}" / "pretrained_model"
        if resume and checkpoint.exists():
            return checkpoint
        checkpoint.mkdir(parents=True)
        (checkpoint / "config.json").write_text("{}")
        if not resume:
            command = benchmark.lerobot_train_command(
                data_root, run_dir, flags, steps=steps, batch_size=batch_size, save_freq=save_freq, seed=seed,
                device=device,
            )
            run_dir.with_name(run_dir.name + ".log").write_text(" ".join(command) + "\nstep:1K\n")
        calls["train"].append((run_dir.name, stop_at, resume))
        return checkpoint

    def fake_eval(checkpoint, task, episodes, seed_start, *, num_inference_steps, episode_length, batch_size,
                  config_overrides, device):
        assert config_overrides == {}  # only diffusion_win methods set a policy field at evaluation
        calls["eval"].append((task, num_inference_steps, batch_size))
        return {"task": task, "num_inference_steps": num_inference_steps, "n_episodes": episodes, "successes": 1,
                "success_rate": 1 / episodes, "success_ci95": [0.0, 0.5], "mean_episode_length": 9.0,
                "median_chunk_latency_ms": 1.0, "per_episode": []}

    monkeypatch.setattr(benchmark, "prepare_demos", lambda task, root, *a: root)
    monkeypatch.setattr(benchmark, "train_policy", fake_train)
    monkeypatch.setattr(benchmark, "evaluate_policy", fake_eval)
    kwargs = {"steps": 5, "episodes": 4, "demos": 2, "size": "bench", "eval_batch_size": 2}
    benchmark.run_success_benchmark(["push-v3"], ["fm10", "fm1"], tmp_path, **kwargs)
    assert calls == {"train": [("fm", 5, False)], "eval": [("push-v3", 10, 2), ("push-v3", 1, 2)]}

    calls = {"train": [], "eval": []}
    rows = benchmark.run_success_benchmark(["push-v3"], ["fm10", "fm1", "onestep_flow"], tmp_path, resume=True, **kwargs)
    # fm: trained and evaluated already
    assert calls == {"train": [("onestep_flow", 5, False)], "eval": [("push-v3", 1, 2)]}
    assert [r["method"] for r in rows] == ["fm10", "fm1", "onestep_flow"]

    # Another command line (here: more steps) is a different run: trained again, not reused, and the
    # previous run (checkpoints and log) is moved aside, not deleted.
    (tmp_path / "results.json").unlink()
    calls = {"train": [], "eval": []}
    train_dir = tmp_path / "train" / "push-v3"
    before = (train_dir / "fm.log").read_text()
    benchmark.run_success_benchmark(["push-v3"], ["fm1"], tmp_path, resume=True, **{**kwargs, "steps": 6})
    assert calls["train"] == [("fm", 6, False)]
    kept = [p for p in train_dir.iterdir() if p.name.startswith("fm.") and p.is_dir()]
    assert len(kept) == 1, sorted(p.name for p in train_dir.iterdir())
    assert (kept[0] / "checkpoints" / "000005" / "pretrained_model" / "config.json").exists()
    assert kept[0].with_name(kept[0].name + ".log").read_text() == before
    assert "trained anew; the previous run is kept at" in capsys.readouterr().out


def write_fake_run(benchmark, data_root, run_dir, flags, *, steps, batch_size, save_freq, stop_at, resume, seed,
                   device="cpu"):
    """What lerobot-train leaves for a benchmark run stopped at `stop_at`: a checkpoint every `save_freq`
    steps, `checkpoints/last` on the newest, and the log headed by the command line (for `_same_run`)."""
    checkpoint = run_dir / "checkpoints" / f"{stop_at:06d}" / "pretrained_model"
    for step in range(save_freq, stop_at + 1, save_freq):
        (run_dir / "checkpoints" / f"{step:06d}" / "pretrained_model").mkdir(parents=True, exist_ok=True)
    last = run_dir / "checkpoints" / "last"
    last.unlink(missing_ok=True)
    last.symlink_to(checkpoint.parent.name)
    if not resume:
        command = benchmark.lerobot_train_command(
            data_root, run_dir, flags, steps=steps, batch_size=batch_size, save_freq=save_freq, seed=seed,
            device=device,
        )
        run_dir.with_name(run_dir.name + ".log").write_text(" ".join(command) + "\n")
    return checkpoint



def fake_evaluation(task, episodes, num_inference_steps):
    """An `evaluate_policy` summary of one success in `episodes` episodes."""
    return {"task": task, "num_inference_steps": num_inference_steps, "n_episodes": episodes, "successes": 1,
            "success_rate": 1 / episodes, "success_ci95": [0.0, 0.5], "mean_episode_length": 9.0,
            "median_chunk_latency_ms": 1.0, "per_episode": []}


def fake_benchmark(monkeypatch, benchmark, fake_train, fake_eval):
    """`run_success_benchmark` with its demos, lerobot-train and evaluation replaced."""
    monkeypatch.setattr(benchmark, "prepare_demos", lambda task, root, *a: root)
    monkeypatch.setattr(benchmark, "train_policy", fake_train)
    monkeypatch.setattr(benchmark, "evaluate_policy", fake_eval)

def test_learning_curve_trains_one_run_and_evaluates_each_checkpoint(monkeypatch, tmp_path):
    import lerobot_onestep.sim.benchmark as benchmark

    calls = {"train": [], "eval": []}

    def fake_train(data_root, run_dir, flags, **kwargs):
        assert (kwargs["steps"], kwargs["save_freq"]) == (30, 10)
        calls["train"].append((run_dir.name, kwargs["stop_at"], kwargs["resume"]))
        return write_fake_run(benchmark, data_root, run_dir, flags, **kwargs)

    def fake_eval(checkpoint, task, episodes, seed_start, *, num_inference_steps, episode_length, batch_size,
                  config_overrides, device):
        step = int(checkpoint.parent.name)
        calls["eval"].append((step, num_inference_steps))
        return {"task": task, "num_inference_steps": num_inference_steps, "n_episodes": episodes,
                "successes": step // 10, "success_rate": step / 40, "success_ci95": [0.0, 1.0],
                "mean_episode_length": 9.0, "median_chunk_latency_ms": 1.0, "per_episode": []}

    monkeypatch.setattr(benchmark, "prepare_demos", lambda task, root, *a: root)
    monkeypatch.setattr(benchmark, "train_policy", fake_train)
    monkeypatch.setattr(benchmark, "evaluate_policy", fake_eval)
    kwargs = {"steps": 30, "episodes": 4, "demos": 2, "size": "bench", "eval_at": [10, 30]}
    rows = benchmark.run_success_benchmark(["push-v3"], ["fm10", "fm1", "maniflow"], tmp_path, **kwargs)
    # Each run paused at step 10 and continued to 30, every run reaching a step before any goes on;
    # both NFEs of the fm run evaluated at each of its checkpoints.
    assert calls["train"] == [("fm", 10, False), ("maniflow", 10, False), ("fm", 30, True), ("maniflow", 30, True)]
    assert calls["eval"] == [(10, 10), (10, 1), (10, 1), (30, 10), (30, 1), (30, 1)]
    assert [(r["method"], r["step"]) for r in rows] == [
        ("fm10", 10), ("fm1", 10), ("maniflow", 10), ("fm10", 30), ("fm1", 30), ("maniflow", 30)
    ]
    # Each row carries the speed of the training segment that led to it: 10 steps from scratch, then 20
    # continued from the step-10 checkpoint.
    assert [r["train_steps"] for r in rows] == [10, 10, 10, 20, 20, 20]
    assert all(r["train_segment_s"] >= 0 and r["train_steps_per_s"] > 0 for r in rows)
    assert (tmp_path / "learning_curves.png").stat().st_size > 0
    assert "| step |" in (tmp_path / "results.md").read_text().replace("step  ", "step ")

    # Resumed after the first point: only the missing checkpoint is trained (continuing the run).
    results = json.loads((tmp_path / "results.json").read_text())
    results["results"] = results["results"][:3]
    (tmp_path / "results.json").write_text(json.dumps(results))
    calls = {"train": [], "eval": []}
    benchmark.run_success_benchmark(["push-v3"], ["fm10", "fm1", "maniflow"], tmp_path, resume=True, **kwargs)
    assert calls["train"] == [("fm", 30, True), ("maniflow", 30, True)]
    assert calls["eval"] == [(30, 10), (30, 1), (30, 1)]

    with pytest.raises(ValueError, match="eval_at"):
        benchmark.run_success_benchmark(["push-v3"], ["fm1"], tmp_path, **{**kwargs, "eval_at": [10, 40]})

    # A costly sampler sharing a run with a cheap one is evaluated at the last point only.
    calls = {"train": [], "eval": []}
    rows = benchmark.run_success_benchmark(
        ["push-v3"], ["fm10", "fm1"], tmp_path / "final_only", final_only=["fm10"], **kwargs
    )
    assert calls["train"] == [("fm", 10, False), ("fm", 30, True)]
    assert calls["eval"] == [(10, 1), (30, 10), (30, 1)]
    assert [(r["method"], r["step"]) for r in rows] == [("fm1", 10), ("fm10", 30), ("fm1", 30)]
    assert json.loads((tmp_path / "final_only" / "results.json").read_text())["final_only"] == ["fm10"]
    with pytest.raises(ValueError, match="final_only names \\['maniflow'\\]"):
        benchmark.run_success_benchmark(["push-v3"], ["fm1"], tmp_path, final_only=["maniflow"], **kwargs)


def test_bench_success_trains_every_method_once_per_training_seed(monkeypatch, tmp_path):
    import lerobot_onestep.sim.benchmark as benchmark

    calls = {"train": [], "eval": []}

    def fake_train(data_root, run_dir, flags, **kwargs):
        calls["train"].append((run_dir.name, kwargs["stop_at"], kwargs["resume"], kwargs["seed"]))
        return write_fake_run(benchmark, data_root, run_dir, flags, **kwargs)

    def fake_eval(checkpoint, task, episodes, seed_start, *, num_inference_steps, **_):
        calls["eval"].append((checkpoint.parents[2].name, int(checkpoint.parent.name), seed_start))
        return fake_evaluation(task, episodes, num_inference_steps)

    fake_benchmark(monkeypatch, benchmark, fake_train, fake_eval)
    kwargs = {"steps": 20, "episodes": 4, "demos": 2, "size": "bench", "eval_at": [10, 20], "seeds": [1000, 7]}
    rows = benchmark.run_success_benchmark(["push-v3"], ["fm1"], tmp_path, **kwargs)
    # Budget-major over seeds too; the default seed keeps the plain run name, so older results resume.
    assert calls["train"] == [("fm", 10, False, 1000), ("fm-seed7", 10, False, 7), ("fm", 20, True, 1000),
                              ("fm-seed7", 20, True, 7)]
    # Every seed is evaluated on the same episodes.
    assert {seed_start for *_, seed_start in calls["eval"]} == {benchmark.DEFAULT_EVAL_SEED_START}
    assert [(r["step"], r["seed"]) for r in rows] == [(10, 1000), (10, 7), (20, 1000), (20, 7)]
    assert json.loads((tmp_path / "results.json").read_text())["seeds"] == [1000, 7]
    assert "--seed=7" in (tmp_path / "train" / "push-v3" / "fm-seed7.log").read_text().splitlines()[0]

    # Adding a seed later trains only that seed's run; the others' evaluations are kept.
    calls = {"train": [], "eval": []}
    rows = benchmark.run_success_benchmark(
        ["push-v3"], ["fm1"], tmp_path, resume=True, **{**kwargs, "seeds": [1000, 7, 8]}
    )
    assert [c[0] for c in calls["train"]] == ["fm-seed8", "fm-seed8"]
    assert len(rows) == 6
    with pytest.raises(ValueError, match="seeds"):
        benchmark.run_success_benchmark(["push-v3"], ["fm1"], tmp_path, **{**kwargs, "seeds": [-1]})


def test_bench_success_trains_and_evaluates_on_the_device_it_is_given(monkeypatch, tmp_path):
    import lerobot_onestep.sim.benchmark as benchmark

    calls = {"train": [], "eval": []}

    def fake_train(data_root, run_dir, flags, **kwargs):
        calls["train"].append(kwargs["device"])
        return write_fake_run(benchmark, data_root, run_dir, flags, **kwargs)

    def fake_eval(checkpoint, task, episodes, seed_start, *, num_inference_steps, device, **_):
        calls["eval"].append(device)
        return fake_evaluation(task, episodes, num_inference_steps)

    fake_benchmark(monkeypatch, benchmark, fake_train, fake_eval)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    kwargs = {"steps": 10, "episodes": 4, "demos": 2, "size": "bench"}
    benchmark.run_success_benchmark(["push-v3"], ["fm10", "fm1"], tmp_path, device="cuda", **kwargs)
    assert calls == {"train": ["cuda"], "eval": ["cuda", "cuda"]}
    assert json.loads((tmp_path / "results.json").read_text())["device"] == "cuda"
    assert "--policy.device=cuda" in (tmp_path / "train" / "push-v3" / "fm.log").read_text().splitlines()[0]

    # Resumed on the CPU, the cuda run is another command line: trained anew, the cuda run kept aside.
    (tmp_path / "results.json").unlink()
    calls = {"train": [], "eval": []}
    benchmark.run_success_benchmark(["push-v3"], ["fm1"], tmp_path, resume=True, **kwargs)
    assert calls == {"train": ["cpu"], "eval": ["cpu"]}
    assert any(p.name.startswith("fm.") and p.is_dir() for p in (tmp_path / "train" / "push-v3").iterdir())

    # No demonstration is made for a device the machine does not have.
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(benchmark, "prepare_demos", lambda *a: pytest.fail("demos made before the device check"))
    with pytest.raises(ValueError, match="CUDA is not available"):
        benchmark.run_success_benchmark(["push-v3"], ["fm1"], tmp_path / "gpu", device="cuda", **kwargs)


def test_bench_success_rejects_a_device_this_machine_lacks_before_doing_work(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit):
        main(["bench", "success", "--methods", "fm1", "--device", "cuda", "--out", "unused"])
    assert "CUDA is not available" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "success", "--methods", "fm1", "--device", "gpu0", "--out", "unused"])
    assert "expected 'cpu', 'cuda' or 'cuda:N'" in capsys.readouterr().err


def test_bench_success_rejects_bad_seeds():
    with pytest.raises(SystemExit):
        main(["bench", "success", "--seeds", "1,x"])


def test_two_stage_method_trains_its_fm_teacher_first_and_points_the_student_at_its_last_checkpoint(
    monkeypatch, tmp_path
):
    import lerobot_onestep.sim.benchmark as benchmark

    calls = []

    def fake_train(data_root, run_dir, flags, **kwargs):
        done = run_dir / "checkpoints" / f"{kwargs['stop_at']:06d}" / "pretrained_model"
        if kwargs["resume"] and done.exists():  # as train_policy: a run that has the checkpoint is not trained
            return done
        calls.append((run_dir.name, kwargs["stop_at"], [f for f in flags if "teacher_path" in f]))
        return write_fake_run(benchmark, data_root, run_dir, flags, **kwargs)

    def fake_eval(checkpoint, task, episodes, seed_start, *, num_inference_steps, **_):
        return fake_evaluation(task, episodes, num_inference_steps)

    fake_benchmark(monkeypatch, benchmark, fake_train, fake_eval)
    kwargs = {"steps": 20, "episodes": 4, "demos": 2, "size": "bench", "eval_at": [10, 20]}
    rows = benchmark.run_success_benchmark(["push-v3"], ["onestep_flow_2stage"], tmp_path, **kwargs)
    teacher = tmp_path / "train" / "push-v3" / "fm" / "checkpoints" / "000020" / "pretrained_model"
    # The teacher (not evaluated: fm10 is not listed) is trained to the end before the student's first step.
    assert calls == [("fm", 20, []), ("onestep_flow_2stage", 10, [f"--policy.teacher_path={teacher}"]),
                     ("onestep_flow_2stage", 20, [f"--policy.teacher_path={teacher}"])]
    assert [(r["method"], r["step"]) for r in rows] == [("onestep_flow_2stage", 10), ("onestep_flow_2stage", 20)]
    assert resolve_method("onestep_flow_2stage").teacher == "fm10"
    assert resolve_method("onestep_flow").teacher is None

    # Listed beside its teacher, the fm run is evaluated at each step and trained only once.
    calls.clear()
    benchmark.run_success_benchmark(["push-v3"], ["fm10", "onestep_flow_2stage"], tmp_path / "both", **kwargs)
    assert [(name, stop) for name, stop, _ in calls] == [
        ("fm", 10), ("fm", 20), ("onestep_flow_2stage", 10), ("onestep_flow_2stage", 20)
    ]
