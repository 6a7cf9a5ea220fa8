"""The warm-up-stable-decay learning-rate schedule and the config's choice of schedule."""

from __future__ import annotations

import pytest
import torch

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.schedule import WarmupStableDecaySchedulerConfig, warmup_stable_decay_factor


def rates(config, num_training_steps: int) -> list[float]:
    optimizer = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=config.peak_lr)
    scheduler = config.build(optimizer, num_training_steps)
    out = []
    for _ in range(num_training_steps):
        out.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return out


@pytest.mark.parametrize("steps", [1_000, 100_000])
def test_wsd_holds_the_peak_and_decays_over_the_last_fraction_of_any_run(steps):
    config = WarmupStableDecaySchedulerConfig(num_warmup_steps=500, peak_lr=1e-3, decay_lr=1e-5, decay_fraction=0.1)
    lr = rates(config, steps)
    warmup = min(500, steps // 20)  # at most 5% of the run
    assert lr[0] < 1e-4 and lr[warmup] == pytest.approx(1e-3)
    decay_start = steps - steps // 10
    assert all(x == pytest.approx(1e-3) for x in lr[warmup:decay_start + 1])
    assert lr[decay_start + steps // 20] == pytest.approx((1e-3 + 1e-5) / 2, rel=1e-3)  # half-way down the cosine
    assert 1e-5 <= lr[-1] < 1.05e-5  # one step short of the end of the cosine
    assert all(a >= b for a, b in zip(lr[decay_start:], lr[decay_start + 1:]))


def test_wsd_without_decay_is_constant_after_the_warm_up():
    lr = rates(WarmupStableDecaySchedulerConfig(num_warmup_steps=0, peak_lr=2e-4, decay_fraction=0.0), 300)
    assert lr == pytest.approx([2e-4] * 300)
    assert warmup_stable_decay_factor(10_000, 300, warmup_steps=0, decay_fraction=0.0, final_ratio=0.0) == 1.0


def test_the_objective_picks_the_schedule_and_the_papers_cosine_decays_early_in_a_short_run():
    default = OneStepFlowConfig(optimizer_lr=2e-4).get_scheduler_preset()
    paper = OneStepFlowConfig(optimizer_lr=2e-4, objective="paper").get_scheduler_preset()
    assert (default.peak_lr, default.decay_lr, default.decay_fraction) == (2e-4, 5e-6, 0.1)
    assert (paper.peak_lr, paper.decay_lr) == (2e-4, 5e-6)
    # Why the choice matters: at mid-run of a 1,000-step run the cosine is at half its peak, wsd at the peak.
    cosine, wsd = rates(paper, 1000), rates(default, 1000)
    assert cosine[500] < 1.1e-4 and wsd[500] == pytest.approx(2e-4)
    # Both end at the decay rate.
    assert cosine[-1] == pytest.approx(5e-6, rel=0.05) and wsd[-1] == pytest.approx(5e-6, rel=0.05)


def test_wsd_scheduler_config_rejects_a_bad_fraction():
    with pytest.raises(ValueError, match="decay_fraction"):
        WarmupStableDecaySchedulerConfig(decay_fraction=-0.1)
