"""Training diagnostics on a synthetic bimodal task, plotted like the paper's appendix figure
"Training dynamics and convergence analysis" (fig:training_curves).

The task has the structure each part of the objective acts on. The state s = (p, g) holds a start
and a goal position in the plane; the expert chunk is the 2-D path from p to g over the horizon:
    x(tau) = p + (g - p) S(tau) + m * BEND * sin(pi tau) * perp(g - p) + HF * sin(2 pi HF_CYCLES tau + 4 p_x) * u
with S the smoothstep 3 tau^2 - 2 tau^3, perp a 90-degree rotation, u the unit vector from p to g and
tau = k / (H - 1). The mode m = +-1 (pass left or right of the straight line) is drawn at random for
every sample and is not in the state, so one observation has two valid chunks (what CFM separates
and plain regression averages); the HF_CYCLES-cycle ripple puts energy in the upper DCT bands (what
DTFC and the high-band spectral error watch).

Training is the lerobot-train step in process with the paper's objective (`objective="paper"`) at the
paper's learning rate (5e-5, `PAPER_LR`): `forward`, backward, gradient clipping, AdamW and the paper's
cosine schedule from the config's presets (the schedule auto-scaled to the run's length, as lerobot-train
does), `policy.update()` after every step. DTFC's curriculum warms up over 20% of the
steps, as in the paper. Every info dict is recorded; the figure shows raw (faint) and smoothed curves.

    python -m lerobot_onestep.bench.diagnostics --steps N --out docs/diagnostics.png [--json PATH]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence

import torch

from lerobot.utils.constants import ACTION, OBS_STATE

from ..configuration_onestep_flow import GRAD_CLIP_NORM, PAPER_LR
from ..modeling_onestep_flow import OneStepFlowPolicy
from . import machine_info, make_config, param_count, vector_features, write_json

STATE_DIM, ACTION_DIM, HORIZON = 4, 2, 16
POSITION_RANGE = 0.7  # start and goal coordinates ~ U[-0.7, 0.7]
BEND = 0.5  # lateral excursion of each mode, relative to |g - p|
HF, HF_CYCLES = 0.08, 5  # ripple amplitude and cycles per chunk (DCT band ~2 * HF_CYCLES of 16)

DIAGNOSTICS_MODEL = {"n_layers": 4, "dim_model": 128, "n_heads": 4, "timestep_embed_dim": 64}

# Panel title, info keys plotted in it (the first on the left axis, a second on a twin axis).
PANELS = (
    ("(a) total loss", ("loss_total",)),
    ("(b) flow loss (CFM)", ("loss_flow",)),
    ("(c) RCAF loss", ("loss_rcaf",)),
    ("(d) DTFC loss", ("loss_dtfc",)),
    ("(e) spectral rel. error, low band", ("spec_rel_err_low",)),
    ("(f) spectral rel. error, high band", ("spec_rel_err_high",)),
    ("(g) RCAF max |xi|", ("rcaf_xi_max",)),
    ("(h) CFM hinge", ("cfm_hinge_active_frac", "cfm_l_neg_mean")),
)


# ========= synthetic task ============


def expert_chunks(state: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
    """Expert action chunks (B, H, 2) for states (B, 4) = (p, g) and modes (B,) in {-1, +1}."""
    p, g = state[:, None, :2], state[:, None, 2:]
    tau = torch.linspace(0.0, 1.0, HORIZON)[None, :, None]
    delta = g - p
    perp = torch.stack([-delta[..., 1], delta[..., 0]], dim=-1)
    unit = delta / delta.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    smooth = 3 * tau**2 - 2 * tau**3
    bend = mode[:, None, None] * BEND * torch.sin(math.pi * tau) * perp
    ripple = HF * torch.sin(2 * math.pi * HF_CYCLES * tau + 4 * p[..., :1]) * unit
    return p + delta * smooth + bend + ripple


def sample_batch(batch_size: int, n_obs_steps: int, generator: torch.Generator) -> tuple[dict, torch.Tensor]:
    """A training batch (the state is static over the observation window) and its modes."""
    state = (torch.rand(batch_size, STATE_DIM, generator=generator) * 2 - 1) * POSITION_RANGE
    mode = torch.randint(0, 2, (batch_size,), generator=generator).float() * 2 - 1
    batch = {
        OBS_STATE: state[:, None].expand(-1, n_obs_steps, -1).contiguous(),
        ACTION: expert_chunks(state, mode),
        f"{ACTION}_is_pad": torch.zeros(batch_size, HORIZON, dtype=torch.bool),
    }
    return batch, mode


@torch.no_grad()
def mode_error(policy: OneStepFlowPolicy, n: int = 256, seed: int = 1) -> dict[str, float]:
    """1-NFE chunks of the acting model vs the two expert modes of each state.

    `to_nearest_mode`: mean squared error to the closer mode. `to_mode_average`: to the mean of the two
    modes (what a mode-averaging policy would output). `between_modes`: their squared distance, the scale.
    """
    g = torch.Generator().manual_seed(seed)
    batch, _ = sample_batch(n, policy.config.n_obs_steps, g)
    state = batch[OBS_STATE][:, -1]
    plus, minus = expert_chunks(state, torch.ones(n)), expert_chunks(state, -torch.ones(n))
    policy.eval()
    noise = torch.randn(n, HORIZON, ACTION_DIM, generator=g)
    chunk = policy.sample_chunk({OBS_STATE: batch[OBS_STATE]}, noise=noise, num_steps=1)
    policy.train()

    def mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return (a - b).square().mean(dim=(1, 2))

    return {
        "to_nearest_mode": torch.minimum(mse(chunk, plus), mse(chunk, minus)).mean().item(),
        "to_mode_average": mse(chunk, 0.5 * (plus + minus)).mean().item(),
        "between_modes": mse(plus, minus).mean().item(),
    }


# ========= training run ============


def run_diagnostics(
    steps: int,
    out: str | None,
    json_path: str | None = None,
    batch_size: int = 64,
    model: Mapping | None = None,
    lr: float | None = None,
    seed: int = 0,
    command: str | None = None,
    verbose: bool = True,
) -> dict:
    """Train for `steps` steps on the synthetic task, plot the diagnostics to `out`, return the summary.

    Args:
        steps: optimizer steps.
        out: PNG path of the 2x4 figure, or None for no figure.
        json_path: where to write the summary, or None.
        batch_size: training batch size.
        model: config overrides of the model size (default `DIAGNOSTICS_MODEL`, 4 layers x 128 wide).
        lr: peak learning rate; None: the paper's 5e-5 (`PAPER_LR`), whatever the model's size.
        seed: seed of the weights, the data and the noise.
        command: the command line shown in the figure title.
        verbose: print progress and the summary.

    Returns:
        {"config", "command", "seconds", "summary": {key: {"first10", "last10"}}, "checks", "mode_error"}
        where first10 / last10 are the means over the first and last 10% of steps.
    """
    log = print if verbose else (lambda *a, **k: None)
    features = vector_features(STATE_DIM, ACTION_DIM)
    overrides = {**DIAGNOSTICS_MODEL, **(model or {}), "optimizer_lr": PAPER_LR if lr is None else lr}
    # The paper's objective, schedule and learning rate (the figure is the paper's), whatever the config's defaults.
    config = make_config(
        overrides, features, objective="paper", horizon=HORIZON, freq_warmup_steps=max(1, round(0.2 * steps))
    )
    torch.manual_seed(seed)
    policy = OneStepFlowPolicy(config).train()
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, num_training_steps=steps)
    generator = torch.Generator().manual_seed(seed)
    command = command or f"run_diagnostics(steps={steps}, batch_size={batch_size})"
    log(f"{command}: {param_count(policy.model) / 1e6:.2f}M params, {steps} steps of batch {batch_size}")

    history: list[dict[str, float]] = []
    start = time.perf_counter()
    for step in range(steps):
        batch, _ = sample_batch(batch_size, config.n_obs_steps, generator)
        loss, info = policy.forward(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.get_optim_params(), GRAD_CLIP_NORM)
        optimizer.step()
        scheduler.step()
        policy.update()
        history.append({**info, "grad_norm": grad_norm.item(), "lr": scheduler.get_last_lr()[0]})
        if verbose and (step + 1) % max(1, steps // 10) == 0:
            log(
                f"  step {step + 1}/{steps}  loss {info['loss_total']:.4f}  "
                f"xi_max {info.get('rcaf_xi_max', float('nan')):.3f}  {time.perf_counter() - start:.0f} s"
            )
    seconds = time.perf_counter() - start

    summary = summarize(history)
    checks = {
        "rcaf_xi_max_falls": summary["rcaf_xi_max"]["last10"] < summary["rcaf_xi_max"]["first10"],
        "loss_total_falls": summary["loss_total"]["last10"] < summary["loss_total"]["first10"],
        "all_finite": all(math.isfinite(v) for row in history for v in row.values()),
    }
    result = {
        "command": command,
        "config": {
            **{k: getattr(config, k) for k in ("n_layers", "dim_model", "n_heads", "horizon", "n_obs_steps")},
            "params": param_count(policy.model),
            "batch_size": batch_size,
            "steps": steps,
            "objective": config.objective,
            "optimizer_lr": config.peak_lr,
            "freq_warmup_steps": config.freq_warmup_steps,
            "cfm_margin": config.cfm_margin,
            "residual_clamp": config.residual_clamp,
        },
        "task": {
            "state_dim": STATE_DIM,
            "action_dim": ACTION_DIM,
            "modes": 2,
            "bend": BEND,
            "ripple": HF,
            "ripple_cycles": HF_CYCLES,
        },
        "machine": {**machine_info(), "loadavg_1min_at_end": round(os.getloadavg()[0], 2)},
        "seconds": seconds,
        "ms_per_step": 1e3 * seconds / steps,
        "summary": summary,
        "checks": checks,
        "mode_error_nfe1": mode_error(policy),
    }
    if out is not None:
        plot(history, result, out)
        result["figure"] = str(out)
    write_json(result, json_path)
    if verbose:
        print(format_summary(result))
    return result


def summarize(history: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float]]:
    """Mean of every recorded value over the first and the last 10% of steps (at least one step each)."""
    n = max(1, len(history) // 10)
    keys = list(history[0])
    out = {}
    for key in keys:
        values = [row[key] for row in history if key in row]
        out[key] = {"first10": sum(values[:n]) / len(values[:n]), "last10": sum(values[-n:]) / len(values[-n:])}
    return out


def format_summary(result: Mapping) -> str:
    lines = [f"{result['command']}  ({result['seconds']:.0f} s, {result['ms_per_step']:.0f} ms/step)"]
    lines.append(f"{'diagnostic':<24}{'first 10%':>12}{'last 10%':>12}")
    for key, v in result["summary"].items():
        lines.append(f"{key:<24}{v['first10']:>12.4g}{v['last10']:>12.4g}")
    lines.append("checks: " + ", ".join(f"{k}={v}" for k, v in result["checks"].items()))
    lines.append("1-NFE mode error: " + ", ".join(f"{k} {v:.4f}" for k, v in result["mode_error_nfe1"].items()))
    return "\n".join(lines)


# ========= figure ============


def smooth(values: Sequence[float], window: int) -> list[float]:
    """Trailing moving average over `window` steps (shorter at the start)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def plot(history: Sequence[Mapping[str, float]], result: Mapping, out: str | os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = list(range(1, len(history) + 1))
    window = max(1, len(history) // 40)
    fig, axes = plt.subplots(2, 4, figsize=(18, 8), constrained_layout=True)
    colors = ("tab:blue", "tab:red")
    for ax, (title, keys) in zip(axes.flat, PANELS, strict=True):
        lines = []
        for i, key in enumerate(keys):
            axis = ax if i == 0 else ax.twinx()
            values = [row.get(key, float("nan")) for row in history]
            axis.plot(steps, values, color=colors[i], alpha=0.2, linewidth=0.8)
            lines += axis.plot(steps, smooth(values, window), color=colors[i], linewidth=1.8, label=key)
            axis.set_ylabel(key, color=colors[i] if len(keys) > 1 else "black")
            if key == "cfm_l_neg_mean":
                margin = result["config"]["cfm_margin"]
                lines.append(axis.axhline(margin, color=colors[i], linestyle="--", label=f"margin m = {margin}"))
            if key == "rcaf_xi_max":
                gamma = result["config"]["residual_clamp"]
                lines.append(axis.axhline(gamma, color="gray", linestyle="--", label=f"clamp gamma = {gamma}"))
            if key == "loss_dtfc":
                warm = result["config"]["freq_warmup_steps"]
                lines.append(axis.axvline(warm, color="gray", linestyle=":", label=f"curriculum ends ({warm})"))
        if len(lines) > 1:
            ax.legend(handles=lines, loc="best", fontsize=8)
        if keys[0] in ("loss_total", "loss_flow", "loss_rcaf"):
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3)
    c = result["config"]
    fig.suptitle(
        f"{result['command']}\n{c['n_layers']} layers x {c['dim_model']} wide x {c['n_heads']} heads "
        f"({c['params'] / 1e6:.2f}M params), batch {c['batch_size']}, {c['steps']} steps, "
        f"peak lr {c['optimizer_lr']:g}, "
        f"DTFC warm-up {c['freq_warmup_steps']} steps; synthetic 2-mode reaching task with a {HF_CYCLES}-cycle ripple; "
        f"smoothing window {window}",
        fontsize=11,
    )
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, required=True)
    parser.add_argument("--out", default="docs/diagnostics.png")
    parser.add_argument("--json", default=None, help="Write the summary as JSON here.")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=None, help="Peak learning rate (default: the paper's 5e-5).")
    parser.add_argument("--n-layers", type=int, default=DIAGNOSTICS_MODEL["n_layers"])
    parser.add_argument("--dim-model", type=int, default=DIAGNOSTICS_MODEL["dim_model"])
    parser.add_argument("--n-heads", type=int, default=DIAGNOSTICS_MODEL["n_heads"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice).")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    raw = sys.argv[1:] if argv is None else argv
    result = run_diagnostics(
        steps=args.steps,
        out=args.out,
        json_path=args.json,
        batch_size=args.batch_size,
        model={"n_layers": args.n_layers, "dim_model": args.dim_model, "n_heads": args.n_heads},
        lr=args.lr,
        seed=args.seed,
        command=" ".join(["python -m lerobot_onestep.bench.diagnostics", *raw]),
    )
    return 0 if result["checks"]["all_finite"] else 1


if __name__ == "__main__":
    sys.exit(main())
