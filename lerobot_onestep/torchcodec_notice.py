"""One line instead of LeRobot's ~80-line torchcodec traceback when FFmpeg's libraries are missing.

LeRobot picks its video decoder each time a dataset (config) is built: it imports torchcodec and, when
that fails, logs the whole loading error (one traceback per FFmpeg version tried, `OSError:
libavutil.so.60: cannot open shared object file`, ...) as a warning and decodes with pyav instead. On a
machine without a system FFmpeg that is every `lerobot-*` command and `lerobot-onestep demo`, and it
reads like a crash. It is harmless: pyav ships its own FFmpeg, and state-only datasets decode no video.
Installing FFmpeg 4-8 (`apt-get install ffmpeg`) makes torchcodec load and the warning disappear.

Every process that imports this package (LeRobot imports it through the `lerobot_policy_` plugin
discovery before it builds any dataset) gets a filter on LeRobot's `import_utils` logger that turns the
first such warning into the line below and drops the repeats. Other warnings pass untouched.
"""

from __future__ import annotations

import logging

LEROBOT_LOGGER = "lerobot.utils.import_utils"
NOTICE = (
    "torchcodec could not be loaded (usually: no system FFmpeg 4-8, libavutil.so.* not found), so LeRobot "
    "decodes videos with pyav instead; this is harmless. Install FFmpeg (e.g. `apt-get install ffmpeg`) to "
    "use torchcodec and silence this line (README: 'The FFmpeg warning')."
)


class TorchcodecNoticeFilter(logging.Filter):
    """Shorten LeRobot's "'torchcodec' is installed but cannot be loaded" warning to `NOTICE`, once."""

    def __init__(self) -> None:
        super().__init__()
        self.shown = False

    def filter(self, record: logging.LogRecord) -> bool:
        if "is installed but cannot be loaded" not in record.getMessage() or "torchcodec" not in record.getMessage():
            return True
        if self.shown:
            return False
        self.shown = True
        record.msg, record.args = NOTICE, ()
        return True


def install() -> None:
    """Add the filter to LeRobot's logger (once per process)."""
    logger = logging.getLogger(LEROBOT_LOGGER)
    if not any(isinstance(f, TorchcodecNoticeFilter) for f in logger.filters):
        logger.addFilter(TorchcodecNoticeFilter())
