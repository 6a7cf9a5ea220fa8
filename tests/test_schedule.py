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


def test_config_picks_the_schedule_and_a_short_cosine_run_decays_early():
    assert OneStepFlowConfig().scheduler_type == "wsd"  # the measured default (the paper: a cosine decay)
    cosine = OneStepFlowConfig(optimizer_lr=2e-4, scheduler_type="cosine").get_scheduler_preset()
    wsd = OneStepFlowConfig(optimizer_lr=2e-4, scheduler_type="wsd", scheduler_decay_fraction=0.2).get_scheduler_preset()
    assert cosine.type == "cosine_decay_with_warmup" and wsd.type == "onestep_warmup_stable_decay"
    assert (wsd.peak_lr, wsd.decay_lr, wsd.decay_fraction) == (2e-4, 5e-6, 0.2)
    # Why the choice matters: at mid-run of a 1,000-step run the cosine is at half its peak, wsd at the peak.
    assert rates(cosine, 1000)[500] < 1.1e-4 and rates(wsd, 1000)[500] == pytest.approx(2e-4)


@pytest.mark.parametrize(
    ("field", "value"), [("scheduler_type", "linear"), ("scheduler_decay_fraction", 1.5), ("scheduler_decay_lr", -1.0)]
)
def test_invalid_schedule_fields_are_named(field, value):
    with pytest.raises(Exception, match=f"OneStepFlowConfig.{field}={value!r} is invalid"):
        OneStepFlowConfig(**{field: value})


def test_wsd_scheduler_config_rejects_a_bad_fraction():
    with pytest.raises(ValueError, match="decay_fraction"):
        WarmupStableDecaySchedulerConfig(decay_fraction=-0.1)


def test_the_papers_benchmark_recipe_keeps_its_cosine_schedule():
    from lerobot_onestep.sim.methods import resolve_method

    assert "--policy.scheduler_type=cosine" in resolve_method("onestep_flow_paper", "bench").train_flags
    assert not any("scheduler_type" in f for f in resolve_method("onestep_flow", "bench").train_flags)
