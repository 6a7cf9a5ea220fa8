"""Exceptions of the onestep_flow plugin whose type matters to how the user sees them."""

from __future__ import annotations


class OneStepFlowConfigError(Exception):
    """An invalid `OneStepFlowConfig` value; the message names the field, the value and what is expected.

    Deliberately not a `ValueError` (nor a `TypeError`): draccus, which builds the config from
    `lerobot-train --policy.*` flags and from a checkpoint's config.json, catches those two around the
    dataclass constructor and replaces them with its generic "Couldn't instantiate class
    OneStepFlowConfig using the given arguments.", so the message never reached the user. Any other
    exception is passed through, and LeRobot prints its text as the last line of the command's output.
    """


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used (broken JSON, wrong policy type, truncated tensors); the
    message names the file, the problem and, inside a training run, the earlier checkpoint to use."""
