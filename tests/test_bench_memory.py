"""The memory benchmark reports a peak RSS and the bytes of the student, its one EMA copy and AdamW's moments."""

from __future__ import annotations

from lerobot_onestep import OneStepFlowConfig
from lerobot_onestep.bench.memory import _features, measure
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy


def test_memory_report_on_cpu():
    r = measure("cpu", batch_size=4, image=False, steps=1, device="cpu")
    # Counted here, on the policy the benchmark builds: one network's parameters, and all the policy holds.
    cfg = OneStepFlowConfig.cpu_preset(device="cpu", freq_warmup_steps=0)
    cfg.input_features, cfg.output_features = _features(image=False).values()
    policy = OneStepFlowPolicy(cfg)
    network_bytes = sum(p.numel() * p.element_size() for p in policy.model.parameters())
    policy_bytes = sum(p.numel() * p.element_size() for p in policy.parameters())
    assert r["params_student"] == sum(p.numel() for p in policy.model.parameters())
    assert r["bytes_student"] == network_bytes and network_bytes == 4 * r["params_student"]  # float32
    assert r["bytes_ema"] == policy_bytes - network_bytes == network_bytes  # one EMA copy, not one per step
    assert r["bytes_adam_state"] == 2 * network_bytes  # AdamW's two moments of the student, none of the EMA
    assert r["ema_on_student_device"]
    assert r["peak_rss_mb"] >= r["rss_before_model_mb"] > 0
    assert len(r["step_s"]) == 1 and r["step_s"][0] > 0
