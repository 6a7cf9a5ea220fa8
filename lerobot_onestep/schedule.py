"""Learning-rate schedules of `OneStepFlowConfig` that fit a run of any length.

LeRobot's `cosine_decay_with_warmup` (the paper's kind of schedule) compresses its whole decay into a
run shorter than `num_decay_steps`: a 1,000-step run spends most of its steps far below the peak. The
warm-up-stable-decay schedule here holds the peak for most of the run and decays only over its last
`decay_fraction`, whatever the run's length, so the same config serves a 1,000-step CPU run and a
100,000-step GPU run; with `decay_fraction=0` it is a constant learning rate after the warm-up.

Registered with LeRobot's scheduler registry (a draccus choice) as `onestep_warmup_stable_decay`, so a
run's saved `train_config.json` names it and `lerobot-train --resume` rebuilds it (the plugin is
imported before the config is parsed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot.optim.schedulers import LRSchedulerConfig
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

# A warm-up takes at most this share of the run, so a short run is not mostly warm-up.
MAX_WARMUP_FRACTION = 0.05


def warmup_stable_decay_factor(
    step: int, num_training_steps: int, *, warmup_steps: int, decay_fraction: float, final_ratio: float
) -> float:
    """The learning rate at optimizer step `step` as a share of the peak.

    Linear warm-up from 1 / (w + 1) to 1 over the first w = min(warmup_steps, 5% of the run) steps; the
    peak until the last `decay_fraction` of the run; then a half cosine from 1 down to `final_ratio`
    (decay_lr / peak_lr), reached at the last step and held after it.
    """
    warmup = min(warmup_steps, int(MAX_WARMUP_FRACTION * num_training_steps))
    if step < warmup:
        return (step + 1) / (warmup + 1)
    decay = int(round(decay_fraction * num_training_steps))
    decay_start = num_training_steps - decay
    if decay == 0 or step < decay_start:
        return 1.0
    progress = min(1.0, (step - decay_start) / decay)
    return final_ratio + (1.0 - final_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


@LRSchedulerConfig.register_subclass("onestep_warmup_stable_decay")
@dataclass
class WarmupStableDecaySchedulerConfig(LRSchedulerConfig):
    """Warm-up, a long stable phase at the peak, and a short cosine decay at the end of the run.

    Args:
        num_warmup_steps: Linear warm-up steps (at most 5% of the run).
        peak_lr: Learning rate of the stable phase (the optimizer's lr).
        decay_lr: Learning rate at the end of the run.
        decay_fraction: Share of the run, at its end, over which the rate decays; 0 keeps the peak to the end.
    """

    num_warmup_steps: int = 500
    peak_lr: float = 2e-4
    decay_lr: float = 5e-6
    decay_fraction: float = 0.1

    def __post_init__(self):
        if not 0.0 <= self.decay_fraction <= 1.0:
            raise ValueError(f"decay_fraction={self.decay_fraction!r} is invalid: expected a number in [0, 1].")
        if not self.peak_lr > 0:
            raise ValueError(f"peak_lr={self.peak_lr!r} is invalid: expected a number > 0.")

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        final_ratio = self.decay_lr / self.peak_lr

        def factor(step: int) -> float:
            return warmup_stable_decay_factor(
                step, num_training_steps, warmup_steps=self.num_warmup_steps or 0,
                decay_fraction=self.decay_fraction, final_ratio=final_ratio,
            )

        return LambdaLR(optimizer, factor, -1)
