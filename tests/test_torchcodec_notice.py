"""LeRobot's torchcodec loading traceback is one explanatory line in every process that loads the plugin."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

from lerobot_onestep.torchcodec_notice import LEROBOT_LOGGER, NOTICE, TorchcodecNoticeFilter

LONG_WARNING = (
    "Could not load libtorchcodec. Likely causes:\n  1. FFmpeg is not properly installed ...\n"
    "[start of libtorchcodec loading traceback]\nFFmpeg version 8:\nTraceback (most recent call last):\n"
    "OSError: libavutil.so.60: cannot open shared object file: No such file or directory\n"
    "[end of libtorchcodec loading traceback].\n"
    "'torchcodec' is installed but cannot be loaded (see the error above). Falling back to 'pyav' as a default decoder."
)


def record(message: str) -> logging.LogRecord:
    return logging.LogRecord(LEROBOT_LOGGER, logging.WARNING, __file__, 1, "%s", (message,), None)


def test_the_traceback_becomes_one_line_once_and_other_warnings_pass():
    notice = TorchcodecNoticeFilter()
    first = record(LONG_WARNING)
    assert notice.filter(first) and first.getMessage() == NOTICE and "\n" not in NOTICE
    assert not notice.filter(record(LONG_WARNING))  # LeRobot repeats it for every dataset it builds
    other = record("'torchcodec' is not available in your platform, falling back to 'pyav'")
    assert notice.filter(other) and other.getMessage().startswith("'torchcodec' is not available")


def test_a_process_that_loads_the_plugin_prints_no_torchcodec_traceback(tmp_path):
    # What lerobot-train, lerobot-eval and lerobot-onestep do: import the plugin, then build datasets.
    code = (
        "import logging; logging.basicConfig()\n"
        "import lerobot_onestep\n"
        "from lerobot.utils.import_utils import get_safe_default_video_backend\n"
        "print(get_safe_default_video_backend(), get_safe_default_video_backend())\n"
    )
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "cannot open shared object file" not in proc.stderr
    backend = proc.stdout.split()[0]
    # Without a loadable FFmpeg (pyav) the notice is printed once; with one there is nothing to explain.
    assert proc.stderr.count(NOTICE) == (1 if backend == "pyav" else 0)
