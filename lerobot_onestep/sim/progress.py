"""A live progress bar of a `lerobot-train` run, fed with the lines it prints.

lerobot-train (0.6.1) redraws a tqdm bar after every step (`Training:  7%|...| 70/1000 [...]`, which a
pipe receives as one line per redraw) and logs one line every `--log_freq` steps (`... step:200
smpl:13K ep:... loss:0.123 ...`, the step rounded once it passes 1000: `step:1K`). The bar takes the
exact step from tqdm (or, without it, counts the logged steps), measures the rate on the wall clock
from the first finished step (startup excluded) and shows steps, rate, ETA and the last logged loss. On a terminal it is redrawn in place every
second; otherwise (a pipe, a log file, CI) a complete line is printed at the first logged step and at
every tenth of the run.
A line is never cut: when the terminal is narrow the bar gets shorter, then goes.
"""

from __future__ import annotations

import re
import shutil
import sys
import threading
import time
from collections.abc import Callable
from typing import TextIO

TQDM_STEP = re.compile(r"Training:\s*\d+%\|[^|]*\|\s*(\d+)/\d+")
STEP_LINE = re.compile(r"\bstep:(\d+(?:\.\d+)?)([KMB]?)\s")
LOSS = re.compile(r"\bloss:(\S+)")
SUFFIX = {"": 1, "K": 1_000, "M": 1_000_000, "B": 1_000_000_000}
BAR_WIDTH = (30, 10)  # widest and narrowest bar before it is left out


def format_duration(seconds: float) -> str:
    """1h02m, 4m05s or 12s."""
    seconds = int(round(max(0.0, seconds)))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


class TrainingProgress:
    """Progress of one lerobot-train run of `total_steps` steps logged every `log_freq` steps.

    Args:
        total_steps: The run's `--steps`.
        log_freq: Its `--log_freq` (None when unknown: the step is then read from the rounded value).
        initial_step: The step a resumed run starts from (its tqdm bar counts from 0 again).
        stream: Where the bar goes.
        interactive: Redraw one line in place (default: whether `stream` is a terminal).
        clock: Seconds, monotonic (injected by the tests).
        width: Line width on a terminal (default: the terminal's).
    """

    def __init__(
        self,
        total_steps: int,
        log_freq: int | None = None,
        *,
        initial_step: int = 0,
        stream: TextIO | None = None,
        interactive: bool | None = None,
        clock: Callable[[], float] = time.monotonic,
        width: int | None = None,
    ):
        self.total = total_steps
        self.log_freq = log_freq
        self.stream = stream or sys.stdout
        self.interactive = self.stream.isatty() if interactive is None else interactive
        self.clock = clock
        self.width = width
        self.start = clock()
        self.initial = initial_step
        self.step = initial_step
        self.loss: str | None = None
        self.tqdm_seen = False
        self.first: tuple[int, float] | None = None  # (step, time) of the first logged line
        self.last_time: float | None = None
        self.printed_tenths = -1  # the first step line is printed too: it brings the first rate
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        if self.interactive:
            self._ticker = threading.Thread(target=self._tick, daemon=True)
            self._ticker.start()

    # ========= input =========

    def feed(self, line: str) -> None:
        """Take one line of lerobot-train's output; lines other than its progress and step lines are ignored."""
        bar, logged = TQDM_STEP.search(line), STEP_LINE.search(line)
        if bar is None and logged is None:
            return
        with self._lock:
            if bar is not None:
                self.tqdm_seen = True
                step = self.initial + int(bar.group(1))
            elif self.tqdm_seen:
                step = self.step  # tqdm already counted this step exactly
            else:
                value, suffix = logged.groups()
                rounded = float(value) * SUFFIX[suffix]
                counted = self.step + self.log_freq if self.log_freq and self.first is not None else None
                # The counted step is exact; the logged one is exact below 1000 and rounded above.
                if counted is not None and (not suffix or abs(counted - rounded) <= 0.5 * SUFFIX[suffix]):
                    step = counted if suffix else int(rounded)
                else:
                    step = int(rounded)
            self.step = min(step, self.total)
            loss = LOSS.search(line) if logged is not None else None
            self.loss = loss.group(1) if loss else self.loss
            now = self.clock()
            if self.first is None and self.step > self.initial:
                self.first = (self.step, now)
            self.last_time = now
            self._show(final=False)

    def close(self) -> None:
        """Stop redrawing and print the final line."""
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join(timeout=2)
        with self._lock:
            self._show(final=True)

    # ========= output =========

    def rate(self) -> float | None:
        """Steps per second between the first and the last logged line (startup excluded)."""
        if self.first is None or self.last_time is None or self.step <= self.first[0]:
            return None
        return (self.step - self.first[0]) / max(1e-9, self.last_time - self.first[1])

    def fields(self, final: bool = False) -> list[str]:
        """The text fields after the bar, each complete."""
        now = self.clock()
        fields = [f"{self.step}/{self.total} steps"]
        rate = self.rate()
        if final:
            fields.append(f"done in {format_duration(now - self.start)}")
        elif self.first is None:
            fields.append(f"starting lerobot-train ({format_duration(now - self.start)})")
        elif rate is None:
            fields.append(f"elapsed {format_duration(now - self.start)}")
        else:
            fields.append(f"{rate:.2f} steps/s" if rate >= 0.1 else f"{1 / rate:.1f} s/step")
            since = now - (self.last_time or now)
            fields.append(f"ETA {format_duration((self.total - self.step) / rate - since)}")
            fields.append(f"elapsed {format_duration(now - self.start)}")
        if self.loss is not None:
            fields.append(f"loss {self.loss}")
        return fields

    def render(self, final: bool = False, width: int | None = None) -> str:
        """The whole line: a bar as wide as `width` allows, then the fields; never cut."""
        text = "  ".join(self.fields(final))
        fraction = self.step / self.total if self.total else 1.0
        widest, narrowest = BAR_WIDTH
        room = widest if width is None else min(widest, width - len(text) - 6)
        if room < narrowest:
            return f"  {text}"
        filled = int(round(fraction * room))
        return f"  [{'#' * filled}{'-' * (room - filled)}] {text}"

    def _terminal_width(self) -> int:
        return self.width or shutil.get_terminal_size((100, 24)).columns

    def _show(self, final: bool) -> None:
        if self.interactive:
            width = self._terminal_width()
            line = self.render(final, width - 1)
            # Pad over the previous, maybe longer, line; the line itself always fits.
            self.stream.write("\r" + line.ljust(width - 1) + ("\n" if final else ""))
            self.stream.flush()
            return
        tenths = int(10 * self.step / self.total) if self.total else 10
        if final or tenths > self.printed_tenths:
            self.printed_tenths = tenths
            self.stream.write(self.render(final) + "\n")
            self.stream.flush()

    def _tick(self) -> None:
        while not self._stop.wait(1.0):
            with self._lock:
                self._show(final=False)
