"""The memory benchmark reports a peak RSS and keeps one EMA copy on the student's device."""

from __future__ import annotations

from lerobot_onestep.bench.memory import measure


def test_memory_report_on_cpu():
    r = measure("cpu", batch_size=4, image=False, steps=1, device="cpu")
    assert r["peak_rss_mb"] >= r["rss_before_model_mb"] > 0
    assert r["ema_on_student_device"]
    assert r["bytes_ema"] == r["bytes_student"]  # one EMA copy, not one per step
    assert r["bytes_adam_state"] == 2 * r["bytes_student"]  # AdamW's two moments, student only
    assert len(r["step_s"]) == 1 and r["step_s"][0] > 0
