"""Where each one-step target converges, computed with an exact teacher on Gaussian-mixture data.

`python -m lerobot_onestep.bench.fixed_point [--json PATH] [--plot PATH]`

At the query of 1-NFE inference, ``(t_s, span) = (0, 1)``, the student's input is the noise itself
(``x_s = x0``), so the regression of a consistency target ``v_target(x0, x1)`` converges to its
average over the data ``x1``: the one-step prediction is ``x0 + E_{x1}[v_target(x0, x1)]``. This
module computes that average with an *exact* teacher (the closed-form marginal velocity of the OT
path for Gaussian-mixture data, and its flow map by fine RK4 integration), for every target variant of
`losses.rcaf_target` and for ManiFlow's, and reports how often the prediction commits to a mode of the data
rather than landing between modes (a blend) or past one. The exact flow map commits for every
noise draw; anything else is a bias of the target itself, present however long one trains.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from .. import losses


@dataclass(frozen=True)
class GaussianMixture:
    """Data ``x1 ~ sum_k w_k N(mu_k, sigma^2 I)`` of shape (K, H, D) means, in normalised action units."""

    means: Tensor
    weights: Tensor
    sigma: float

    def sample(self, n: int, generator: torch.Generator) -> Tensor:
        k = torch.multinomial(self.weights, n, replacement=True, generator=generator)
        noise = torch.randn((n, *self.means.shape[1:]), generator=generator, dtype=self.means.dtype)
        return self.means[k] + self.sigma * noise

    def velocity(self, x: Tensor, t: Tensor) -> Tensor:
        """The marginal velocity ``u(x, t) = E[x1 - x0 | x_t = x]`` of the OT path, in closed form.

        Per component, ``x_t ~ N(t mu_k, s^2 I)`` with ``s^2 = (1 - t)^2 + t^2 sigma^2``, and
        ``E[x1 - x0 | x_t, k] = mu_k + (t sigma^2 - (1 - t)) / s^2 (x - t mu_k)``; the components are
        weighted by their posterior responsibilities.
        """
        tb = t.reshape(-1, 1, 1, 1)  # (B, 1, 1, 1) against (B, K, H, D)
        mu = self.means.unsqueeze(0)
        var = (1 - tb) ** 2 + tb**2 * self.sigma**2
        diff = x.unsqueeze(1) - tb * mu
        d = x[0].numel()
        log_resp = (
            torch.log(self.weights).reshape(1, -1)
            - 0.5 * diff.square().sum(dim=(2, 3)) / var.reshape(-1, 1)
            - 0.5 * d * torch.log(var.reshape(-1, 1))
        )
        resp = torch.softmax(log_resp, dim=1).unsqueeze(-1).unsqueeze(-1)
        per_component = mu + (tb * self.sigma**2 - (1 - tb)) / var * diff
        return (resp * per_component).sum(dim=1)

    def flow(self, x: Tensor, t_from: Tensor, t_to: Tensor, steps: int = 200) -> Tensor:
        """The exact flow map from ``t_from`` to ``t_to`` (per sample), by RK4 with `steps` steps."""
        h = (t_to - t_from) / steps
        hb = h.reshape(-1, 1, 1)
        t = t_from.clone()
        for _ in range(steps):
            k1 = self.velocity(x, t)
            k2 = self.velocity(x + 0.5 * hb * k1, t + 0.5 * h)
            k3 = self.velocity(x + 0.5 * hb * k2, t + 0.5 * h)
            k4 = self.velocity(x + hb * k3, t + h)
            x = x + hb * (k1 + 2 * k2 + 2 * k3 + k4) / 6
            t = t + h
        return x

    def teacher(self, steps: int = 200) -> losses.VelocityField:
        """The exact span-conditioned teacher: ``v(x, t, 0) = u(x, t)``, and for ``dt > 0`` the average
        velocity ``(flow_{t -> t + dt}(x) - x) / dt`` that a perfectly trained student would predict."""

        def velocity(x: Tensor, t: Tensor, dt: Tensor) -> Tensor:
            out = self.velocity(x, t)
            moving = dt > 0
            if bool(moving.any()):
                end = self.flow(x[moving], t[moving], t[moving] + dt[moving], steps)
                out[moving] = (end - x[moving]) / dt[moving].reshape(-1, 1, 1)
            return out

        return velocity

    def nearest_mode_distance(self, x: Tensor) -> Tensor:
        """RMS distance (per element) of each chunk to its nearest mode mean, shape (B,)."""
        diff = x.unsqueeze(1) - self.means.unsqueeze(0)
        return diff.square().mean(dim=(2, 3)).sqrt().amin(dim=1)


def bimodal_chunks(horizon: int = 16, action_dim: int = 2, separation: float = 0.6, sigma: float = 0.05) -> GaussianMixture:
    """Two equally likely action chunks that leave the start along mirrored arcs (like the point mass's
    left and right routes), in normalised units; ``separation`` is each arc's peak lateral offset."""
    s = torch.linspace(0, 1, horizon, dtype=torch.float64)
    forward = (0.8 * s - 0.4).unsqueeze(-1)
    lateral = (separation * torch.sin(math.pi * s)).unsqueeze(-1)
    dims = [forward, lateral] + [torch.zeros_like(forward)] * (action_dim - 2)
    left = torch.cat(dims, dim=-1)
    right = left.clone()
    right[..., 1] = -right[..., 1]
    return GaussianMixture(torch.stack([left, right]), torch.tensor([0.5, 0.5], dtype=torch.float64), sigma)


# Targets compared: (label, kind, keyword arguments of `losses.rcaf_target`). With the exact teacher,
# the direct form's value is the target's self-consistent fixed point (v_long = rho v_anchor + D_rec / dt
# once the student is the teacher); the residual form's value is one regression step taken from the
# exact flow map, which shows whether the flow map is a fixed point at all (and, for the paper's anchor,
# how the gain k = 1 / rho pushes it away).
TARGETS: tuple[tuple[str, str, dict], ...] = (
    ("the paper's fixed point (data anchor, rho=0.05)", "rcaf", {"anchor_ratio": 0.05, "form": "direct"}),
    ("the paper's fixed point (data anchor, rho=0.1)", "rcaf", {"anchor_ratio": 0.1, "form": "direct"}),
    ("the paper's fixed point (data anchor, rho=0.2)", "rcaf", {"anchor_ratio": 0.2, "form": "direct"}),
    ("the paper's residual target, one step from the flow map (rho=0.2)", "rcaf", {"anchor_ratio": 0.2}),
    ("ManiFlow", "maniflow", {}),
    ("model anchor, residual form (rho=0.2)", "rcaf", {"anchor_ratio": 0.2, "anchor": "model"}),
    ("model anchor, direct form (rho=0.2)", "rcaf", {"anchor_ratio": 0.2, "anchor": "model", "form": "direct"}),
    (
        "instantaneous tail, N=9 (rho=0.2)",
        "rcaf",
        {"anchor_ratio": 0.2, "anchor": "model", "form": "direct", "tail": "instantaneous", "recursive_steps": 9},
    ),
)


def fixed_point_prediction(
    data: GaussianMixture,
    x0: Tensor,
    kind: str,
    *,
    n_data: int = 256,
    generator: torch.Generator,
    teacher: losses.VelocityField | None = None,
    **target_kwargs,
) -> Tensor:
    """The converged one-step prediction ``x0 + E_{x1}[v_target]`` at (0, 1) for each noise draw.

    The average over ``x1`` uses `n_data` samples of the data per noise draw (the same for every draw).
    `kind` is "rcaf" (`losses.rcaf_target` with `target_kwargs`: anchor_ratio, anchor, form, ...) or
    "maniflow" (`losses.maniflow_target`). The exact teacher of `data` is used unless one is given.
    """
    teacher = teacher or data.teacher()
    n_noise = x0.shape[0]
    x1 = data.sample(n_data, generator)
    # Every (noise, data) pair, noise-major: (n_noise * n_data, H, D).
    x0_rep = x0.repeat_interleave(n_data, dim=0)
    x1_rep = x1.repeat(n_noise, 1, 1)
    zeros = torch.zeros(x0_rep.shape[0], dtype=x0.dtype)
    ones = torch.ones_like(zeros)
    if kind == "rcaf":
        args = {"recursive_steps": 2, "residual_clamp": 5.0} | target_kwargs
        v_target = losses.rcaf_target(teacher, x0_rep, x1_rep, zeros, ones, **args).v_target
    elif kind == "maniflow":
        _, v_target = losses.maniflow_target(teacher, x0_rep, x1_rep, zeros, ones)
    else:
        raise ValueError(f"Unknown target kind {kind!r}; expected 'rcaf' or 'maniflow'.")
    return x0 + v_target.reshape(n_noise, n_data, *x0.shape[1:]).mean(dim=1)


def analyse(
    n_noise: int = 200,
    n_data: int = 256,
    seed: int = 0,
    commit_radius: float | None = None,
    flow_steps: int = 200,
) -> dict:
    """The fixed point of every target in `TARGETS` on `bimodal_chunks()`, against the exact flow map.

    A prediction *commits* when its RMS distance to the nearest mode mean is below `commit_radius`
    (default 3 sigma of the data: a sample of the data lies that close with overwhelming probability);
    otherwise it is *off-mode*: a blend between the modes, or an overshoot past one. Also reported: the RMS distance to the exact flow map of the same noise.
    `flow_steps` RK4 steps integrate the exact flow map and the teacher's long spans.
    """
    data = bimodal_chunks()
    radius = 3 * data.sigma if commit_radius is None else commit_radius
    gen = torch.Generator().manual_seed(seed)
    x0 = torch.randn((n_noise, *data.means.shape[1:]), generator=gen, dtype=torch.float64)
    exact = data.flow(x0, torch.zeros(n_noise, dtype=x0.dtype), torch.ones(n_noise, dtype=x0.dtype), flow_steps)
    teacher = data.teacher(flow_steps)
    rows = []

    def row(label: str, prediction: Tensor) -> dict:
        committed = data.nearest_mode_distance(prediction) < radius
        return {
            "target": label,
            "mode_commitment": committed.double().mean().item(),
            "off_mode_fraction": 1.0 - committed.double().mean().item(),
            "rms_to_flow_map": (prediction - exact).square().mean(dim=(1, 2)).sqrt().mean().item(),
        }

    rows.append(row("exact flow map", exact))
    for label, kind, kwargs in TARGETS:
        prediction = fixed_point_prediction(data, x0, kind, n_data=n_data, generator=gen, teacher=teacher, **kwargs)
        rows.append(row(label, prediction))
    return {
        "data": {
            "modes": int(data.means.shape[0]),
            "horizon": int(data.means.shape[1]),
            "action_dim": int(data.means.shape[2]),
            "sigma": data.sigma,
            "mode_rms_separation": (data.means[0] - data.means[1]).square().mean().sqrt().item(),
        },
        "n_noise": n_noise,
        "n_data": n_data,
        "seed": seed,
        "commit_radius": radius,
        "flow_steps": flow_steps,
        "rows": rows,
    }


def markdown(result: dict) -> str:
    lines = [
        "| target at (t_s, dt) = (0, 1) | mode commitment | off-mode fraction | RMS distance to the flow map |",
        "| --- | --- | --- | --- |",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['target']} | {r['mode_commitment']:.2f} | {r['off_mode_fraction']:.2f} | {r['rms_to_flow_map']:.3f} |"
        )
    return "\n".join(lines)


def plot(result: dict, path: str | Path, n_noise: int = 60, seed: int = 0) -> None:
    """The lateral action (second dim) of one-step predictions along the chunk, per target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = bimodal_chunks()
    gen = torch.Generator().manual_seed(seed)
    x0 = torch.randn((n_noise, *data.means.shape[1:]), generator=gen, dtype=torch.float64)
    panels = [("exact flow map", None, {})] + [
        t for t in TARGETS if "rho=0.2)" in t[0] or t[1] == "maniflow"
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.0), sharey=True)
    steps = torch.arange(data.means.shape[1])
    commitment = {r["target"]: r["mode_commitment"] for r in result["rows"]}
    for ax, (label, kind, kwargs) in zip(axes, panels, strict=True):
        if kind is None:
            pred = data.flow(x0, torch.zeros(n_noise, dtype=x0.dtype), torch.ones(n_noise, dtype=x0.dtype))
        else:
            pred = fixed_point_prediction(data, x0, kind, n_data=128, generator=gen, **kwargs)
        for chunk in pred:
            ax.plot(steps, chunk[:, 1], color="tab:blue", alpha=0.25, lw=0.8)
        for mode in data.means:
            ax.plot(steps, mode[:, 1], color="black", lw=1.5, ls="--")
        ax.set_title(f"{label}\ncommitment {commitment.get(label, float('nan')):.2f}", fontsize=8)
        ax.set_xlabel("chunk step")
    axes[0].set_ylabel("lateral action (normalised)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--noise", type=int, default=200, help="noise draws x0 (default 200)")
    parser.add_argument("--data", type=int, default=256, help="data samples x1 averaged per draw (default 256)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the result here")
    parser.add_argument("--plot", help="write the figure here (PNG)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    result = analyse(args.noise, args.data, args.seed)
    print(markdown(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    if args.plot:
        plot(result, args.plot, seed=args.seed)


if __name__ == "__main__":
    main()
