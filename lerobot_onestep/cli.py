"""`lerobot-onestep`: the simulated demo and benchmarks of the onestep_flow policy.

    lerobot-onestep demo [--out outputs/demo] [--steps N] [--episodes-train N] [--episodes-eval N] [--fast]
    lerobot-onestep bench success --tasks push-v3 --steps 3000 --eval-at 1000,3000 --methods onestep_flow,act
    lerobot-onestep bench latency [--quick] --json PATH
    lerobot-onestep bench gpu --json PATH [--tiny] [--out DIR]
    lerobot-onestep bench figures --bench DIR [DIR ...] --out DIR
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

# Defaults of `demo`: (full run, --fast). The full run's: on reach-v3 at bench size, 1,500 steps on 60
# demonstrations reached 1.00 at 1 NFE (50 episodes), 1,000 steps on 30 0.90 and 2,000 steps on 30 0.96.
DEMO_DEFAULTS = {
    "steps": (1500, 200),
    "episodes_train": (60, 10),
    "episodes_eval": (50, 10),
}


def _add_demo_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="reach-v3 demos -> lerobot-train onestep_flow (bench size) -> evaluate at 1 and 10 NFE",
        description=(
            "Generate scripted-expert reach-v3 demonstrations, train onestep_flow at the benchmark's size (DiTX 4 x "
            "128) with lerobot-train, "
            "evaluate the checkpoint at 1 and 10 NFE on held-out seeds, and write results.json, results.md and "
            "success.png under --out."
        ),
    )
    p.add_argument("--out", default="outputs/demo", help="output directory (default: outputs/demo)")
    def with_defaults(what: str, key: str) -> str:
        full, fast = DEMO_DEFAULTS[key]
        return f"{what} (default {full}; --fast {fast})"

    p.add_argument("--steps", type=int, help=with_defaults("training steps", "steps"))
    p.add_argument("--episodes-train", type=int, help=with_defaults("demonstration episodes", "episodes_train"))
    p.add_argument("--episodes-eval", type=int, help=with_defaults("evaluation episodes per NFE", "episodes_eval"))
    p.add_argument("--fast", action="store_true", help="a few-minute smoke run with smaller defaults")
    p.add_argument(
        "--retrain",
        action="store_true",
        help="train anew even when --out holds a finished run of the same command (the old run is moved "
        "aside to train/onestep_flow.<timestamp>, never deleted)",
    )
    p.add_argument("--batch-size", type=int, default=32, help="training batch size (default 32)")
    p.add_argument("--episode-length", type=int, default=200, help="evaluation steps before failure (default 200)")
    p.add_argument("--nfe", default="1,10", help="comma-separated NFE to evaluate at (default 1,10)")
    p.add_argument(
        "--policy-arg",
        action="append",
        default=[],
        metavar="FLAG",
        help="extra lerobot-train flag, repeatable, e.g. --policy-arg=--policy.n_layers=2",
    )


def _add_bench_parser(subparsers) -> None:
    from .sim.methods import METHODS
    from .sim.tasks import TASK_HELP

    bench = subparsers.add_parser(
        "bench",
        help="benchmarks: success (Meta-World, SO-101, point mass), figures (point-mass pictures), latency or gpu",
    )
    kinds = bench.add_subparsers(dest="bench", required=True)

    s = kinds.add_parser(
        "success",
        help="train each method on the same demos and steps, evaluate on the same seeds",
        description="Train each method on the same scripted demos with lerobot-train and evaluate it on the same "
        "held-out episodes. The defaults are the harness of docs/benchmarks.md.\n\nmethods:\n"
        + "\n".join(f"  {name:<20} {text}" for name, text in METHODS.items())
        + "\n  (append @N to evaluate at N NFE; other settings: --train-arg=--policy.<field>=<value>)"
        + f"\n\ntasks: {TASK_HELP}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument("--tasks", nargs="+", default=["push-v3"], metavar="TASK", help="tasks (default push-v3; below)")
    s.add_argument("--methods", default="onestep_flow,act", metavar="LIST", help="methods (default onestep_flow,act)")
    s.add_argument("--steps", type=int, default=3000, metavar="N", help="training steps per run (default 3000)")
    s.add_argument("--eval-at", metavar="LIST", help="steps to evaluate at, e.g. 1000,3000 (default: --steps)")
    s.add_argument("--seeds", default="1000", metavar="LIST", help="training seeds, e.g. 1000,1001 (default 1000)")
    s.add_argument("--episodes", type=int, default=50, metavar="N", help="evaluation episodes (default 50)")
    s.add_argument("--demos", type=int, default=30, metavar="N", help="demonstration episodes (default 30)")
    s.add_argument("--batch-size", type=int, default=32, metavar="N", help="training batch size (default 32)")
    s.add_argument(
        "--size", default="bench", choices=["cpu", "bench", "curve"], metavar="SIZE",
        help="bench (DiTX 4x128, default), cpu (4x256) or curve (2x64); baselines matched",
    )
    s.add_argument(
        "--obs-type", default="state", choices=["state", "pixels_state", "pixels_agent_pos", "pointcloud_state"],
        metavar="TYPE", help="state (default), pixels_state, pixels_agent_pos or pointcloud_state",
    )
    s.add_argument("--image-size", type=int, default=84, metavar="PX", help="camera image side (default 84)")
    s.add_argument("--num-points", type=int, default=512, metavar="N", help="points per cloud (default 512)")
    s.add_argument("--episode-length", type=int, metavar="N", help="steps before failure (default: the task's)")
    s.add_argument("--eval-batch-size", type=int, default=10, metavar="N", help="episodes side by side (default 10)")
    s.add_argument("--train-arg", action="append", default=[], metavar="FLAG", help="extra lerobot-train flag")
    s.add_argument("--resume", action="store_true", help="continue the runs and evaluations of the same command")
    s.add_argument("--final-only", default="", metavar="LIST", help="methods evaluated at the last step only")
    s.add_argument("--device", default="cpu", metavar="DEV", help="torch device: cpu, cuda or cuda:N (default cpu)")
    s.add_argument("--out", default="outputs/bench_success", metavar="DIR", help="output folder")

    fig = kinds.add_parser(
        "figures",
        help="pictures of the multimodal track from a bench success run on pointmass-bimodal",
        description="Rollouts on the map, sampler paths of 100 noise samples, DCT spectra of sampled chunks.",
    )
    fig.add_argument(
        "--bench", dest="bench_path", nargs="+", required=True, help="output directories of bench success runs"
    )
    fig.add_argument("--out", required=True, help="where to write rollouts.png, flows.png, spectrum.png")

    lat = kinds.add_parser("latency", help="per-chunk inference latency of onestep_flow and baselines")
    lat.add_argument("--quick", action="store_true", help="fewer repetitions and sizes")
    lat.add_argument("--json", required=True, help="where to write the results JSON")

    gpu = kinds.add_parser(
        "gpu",
        help="the first GPU run: paper-size chunk latency (fp32, bf16, compiled) and 3,000 steps on push-v3",
        description="On one CUDA GPU, in under 8 minutes: onestep_flow's paper-size chunk at NFE 1 and 10 (inference "
        "cache on and off, float32 and bf16 autocast, torch.compile) beside ACT and diffusion at matched sizes, "
        "then onestep_flow at bench size trained on push-v3 for 3,000 steps and evaluated at 1,000 and 3,000; one "
        "JSON. Refuses to run without CUDA unless --tiny.",
    )
    gpu.add_argument("--json", required=True, help="where to write the results JSON")
    gpu.add_argument(
        "--out", default="outputs/bench_gpu", metavar="DIR",
        help="the training run's folder (default outputs/bench_gpu)",
    )
    gpu.add_argument(
        "--tiny", action="store_true", help="a CPU smoke run: tiny model, few repetitions, a 4-step training run"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lerobot-onestep", description="Simulated demo and benchmarks of onestep_flow."
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    _add_demo_parser(subparsers)
    _add_bench_parser(subparsers)
    return parser


def _positive(parser: argparse.ArgumentParser, name: str, value: int) -> int:
    if value < 1:
        parser.error(f"{name} must be >= 1; got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")

    if args.command == "demo":
        from .sim.benchmark import run_demo

        preset = 1 if args.fast else 0
        values = {
            key: DEMO_DEFAULTS[key][preset] if getattr(args, key) is None else getattr(args, key)
            for key in DEMO_DEFAULTS
        }
        for key, value in values.items():
            _positive(parser, "--" + key.replace("_", "-"), value)
        try:
            nfe = [int(n) for n in args.nfe.split(",") if n.strip()]
        except ValueError:
            parser.error(f"--nfe must be comma-separated integers; got {args.nfe!r}")
        run_demo(
            args.out,
            steps=values["steps"],
            episodes_train=values["episodes_train"],
            episodes_eval=values["episodes_eval"],
            batch_size=_positive(parser, "--batch-size", args.batch_size),
            episode_length=args.episode_length,
            nfe=nfe,
            policy_args=args.policy_arg,
            retrain=args.retrain,
        )
        return 0

    if args.bench == "success":
        from .sim.benchmark import run_success_benchmark
        from .sim.methods import resolve_method

        from .sim.tasks import get_task
        from .sim.train import check_device

        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        try:
            for method in methods:
                resolve_method(method, args.size)
            for task in args.tasks:
                get_task(task).env_config(obs_type=args.obs_type)
            check_device(args.device)
        except ValueError as err:
            parser.error(str(err))
        eval_at = None
        if args.eval_at:
            try:
                eval_at = [int(n) for n in args.eval_at.split(",") if n.strip()]
            except ValueError:
                parser.error(f"--eval-at must be comma-separated integers; got {args.eval_at!r}")
            if not eval_at or min(eval_at) < 1 or max(eval_at) > args.steps:
                parser.error(f"--eval-at steps must lie in [1, --steps={args.steps}]; got {args.eval_at!r}")
        try:
            seeds = [int(n) for n in args.seeds.split(",") if n.strip()]
        except ValueError:
            parser.error(f"--seeds must be comma-separated integers; got {args.seeds!r}")
        if not seeds or min(seeds) < 0:
            parser.error(f"--seeds must be one or more integers >= 0; got {args.seeds!r}")
        final_only = [m.strip() for m in args.final_only.split(",") if m.strip()]
        if not_listed := [m for m in final_only if m not in methods]:
            parser.error(f"--final-only names {not_listed}, which --methods does not list ({','.join(methods)}).")
        run_success_benchmark(
            args.tasks,
            methods,
            args.out,
            steps=_positive(parser, "--steps", args.steps),
            episodes=_positive(parser, "--episodes", args.episodes),
            demos=_positive(parser, "--demos", args.demos),
            batch_size=_positive(parser, "--batch-size", args.batch_size),
            episode_length=args.episode_length,
            size=args.size,
            obs_type=args.obs_type,
            image_size=_positive(parser, "--image-size", args.image_size),
            num_points=_positive(parser, "--num-points", args.num_points),
            extra_flags=args.train_arg,
            resume=args.resume,
            eval_batch_size=_positive(parser, "--eval-batch-size", args.eval_batch_size),
            eval_at=eval_at,
            final_only=final_only,
            seeds=seeds,
            device=args.device,
        )
        return 0

    if args.bench == "figures":
        from .bench.multimodal import make_figures

        summary = make_figures(args.bench_path, args.out)
        print(f"Wrote rollouts.png, flows.png and spectrum.png in {args.out}; high-band energy / expert's:")
        for method, ratio in summary["high_band_ratio"].items():
            print(f"  {method}: {ratio:.2f}")
        return 0

    if args.bench == "gpu":
        from .bench.gpu import require_cuda, run_gpu_bench

        if not args.tiny:
            try:
                require_cuda()
            except ValueError as err:
                parser.error(str(err))
        run_gpu_bench(args.json, out=args.out, tiny=args.tiny)
        return 0

    # bench latency: written and maintained in lerobot_onestep.bench.latency.
    from .bench.latency import run_latency

    run_latency(quick=args.quick, json_path=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
