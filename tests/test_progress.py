"""The demo's training progress bar: steps, rate, ETA and loss from lerobot-train's lines, never cut."""

from __future__ import annotations

import io
import re

from lerobot_onestep.sim.progress import TrainingProgress, format_duration


def step_line(step: str, loss: str = "0.123") -> str:
    return (
        f"INFO 2026-01-01 00:00:00 ot_train.py:641 step:{step} smpl:13K ep:80 epch:0.58 loss:{loss} "
        "grdn:1.234 lr:2.0e-04 updt_s:0.512 data_s:0.101\n"
    )


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_steps_rate_eta_and_loss_from_lerobot_train_lines():
    clock, out = Clock(), io.StringIO()
    bar = TrainingProgress(1000, 100, stream=out, interactive=False, clock=clock)
    clock.now = 20.0
    bar.feed("INFO loading dataset ...\n")  # not a step line
    bar.feed(step_line("100", "0.900"))
    clock.now = 70.0
    bar.feed(step_line("200", "0.500"))
    assert bar.step == 200 and bar.rate() == 2.0
    line = bar.render()
    assert "200/1000 steps" in line and "2.00 steps/s" in line and "ETA 6m40s" in line and "loss 0.500" in line
    assert "[######------------------------]" in line


def test_rounded_steps_past_1000_are_counted_exactly():
    bar = TrainingProgress(3000, 100, stream=io.StringIO(), interactive=False, clock=Clock())
    for step in range(100, 1000, 100):
        bar.feed(step_line(str(step)))
    for step in range(1000, 2100, 100):
        bar.feed(step_line(f"{step / 1000:.0f}K"))  # as LeRobot's format_big_number logs it
        assert bar.step == step


def test_a_pipe_gets_the_first_step_one_complete_line_per_tenth_and_a_final_line():
    clock, out = Clock(), io.StringIO()
    bar = TrainingProgress(100, 5, stream=out, interactive=False, clock=clock)
    for step in range(5, 105, 5):
        clock.now += 3
        bar.feed(step_line(str(step), "0.0123456789"))
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 12 and lines[0].startswith("  [") and "5/100 steps" in lines[0]
    assert "done in 1m00s" in lines[-1]
    assert all(line.endswith("loss 0.0123456789") for line in lines[1:])  # the loss as logged, whole


def test_a_narrow_terminal_shortens_the_bar_and_never_cuts_a_number():
    clock = Clock()
    bar = TrainingProgress(1000, 10, stream=io.StringIO(), interactive=False, clock=clock)
    bar.feed(step_line("10", "12345.678"))
    clock.now = 10.0
    bar.feed(step_line("20", "12345.678"))
    fields = "  ".join(bar.fields())
    for width in (200, 100, 80, 60, 30):
        line = bar.render(width=width)
        assert line.endswith(fields)  # every field whole, whatever the width
        if len(fields) + 16 <= width:
            assert len(line) <= width and re.search(r"\[#*-+\]", line)
        else:
            assert "[" not in line


def test_on_a_terminal_the_line_is_redrawn_in_place():
    out = io.StringIO()
    bar = TrainingProgress(10, 1, stream=out, interactive=True, clock=Clock(), width=120)
    bar.feed(step_line("1"))
    bar.close()
    text = out.getvalue()
    assert text.startswith("\r") and text.endswith("\n") and text.count("\n") == 1
    assert "10/10" not in text and "1/10 steps" in text


def test_lerobot_trains_tqdm_redraws_give_the_exact_step_between_log_lines():
    clock, out = Clock(), io.StringIO()
    bar = TrainingProgress(1000, 10, stream=out, interactive=False, clock=clock)
    bar.feed("Training:   0%|          | 0/1000 [00:00<?, ?step/s]\n")
    assert bar.first is None  # startup does not count in the rate
    for step in range(1, 13):
        clock.now = 5.0 + step
        tqdm = f"Training:   1%|          | {step}/1000 [00:{step:02d}<15:54,  1.04step/s]"
        # the redraw that precedes a log line arrives joined to it
        bar.feed(tqdm + (step_line(str(step), "0.777") if step == 10 else "\n"))
    assert bar.step == 12 and bar.loss == "0.777" and bar.rate() == 1.0
    bar.feed(step_line("1K"))  # a log line alone never moves tqdm's exact count
    assert bar.step == 12


def test_a_resumed_run_counts_from_its_checkpoint_step():
    # A resumed lerobot-train starts its tqdm bar at 0 again, for the steps left.
    clock, out = Clock(), io.StringIO()
    bar = TrainingProgress(10000, 200, initial_step=3000, stream=out, interactive=False, clock=clock)
    bar.feed("Training:   0%|          | 0/7000 [00:00<?, ?step/s]\n")
    assert bar.step == 3000 and bar.first is None
    for step in (100, 200):
        clock.now = step / 10
        bar.feed(f"Training:   1%|          | {step}/7000 [00:10<11:40, 10.0step/s]\n")
    assert bar.step == 3200 and bar.rate() == 10.0
    assert bar.fields()[0] == "3200/10000 steps"


def test_format_duration():
    assert [format_duration(s) for s in (5, 65, 3725)] == ["5s", "1m05s", "1h02m"]
