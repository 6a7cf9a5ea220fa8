"""Checks of the files of a saved onestep_flow checkpoint, so a damaged file is named with its fix.

LeRobot reads config.json, model.safetensors and training_state/ with bare `json.load` and
safetensors calls, whose errors (a JSONDecodeError with a line number, "header too small") name no
file. These checks run first, where the plugin is called: `OneStepFlowPolicy.from_pretrained` (every
load, and `lerobot-train --resume=true`'s, which happens before LeRobot reads training_state/).
"""

from __future__ import annotations

import json
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import CHECKPOINTS_DIR, PRETRAINED_MODEL_DIR, TRAINING_STATE_DIR

from .errors import CheckpointError

POLICY_TYPE = "onestep_flow"
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


def read_json(path: Path) -> object:
    """The JSON in `path`; a half-written or hand-broken file raises CheckpointError naming it."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(
            f"{path} is not valid JSON ({err.msg} at line {err.lineno} column {err.colno}): the file is "
            f"truncated or was edited by hand.{earlier_checkpoint_hint(path)}"
        ) from None
    except UnicodeDecodeError as err:
        raise CheckpointError(f"{path} is not a text file ({err}).{earlier_checkpoint_hint(path)}") from None


def check_safetensors(path: Path) -> None:
    """Raise CheckpointError naming `path` if its header or its extent is broken (read without loading)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            f.keys()
    except Exception as err:  # SafetensorError: truncated, empty or not a safetensors file
        raise CheckpointError(
            f"Could not read {path}: {err}. The file is truncated or corrupt (was the run stopped while "
            f"saving?).{earlier_checkpoint_hint(path)}"
        ) from None


def check_config_file(path: Path) -> dict:
    """Read a checkpoint's config.json and check it is an onestep_flow config (the `type` field)."""
    config = read_json(path)
    if not isinstance(config, dict):
        raise CheckpointError(f"{path} must hold a JSON object (the policy config); got {type(config).__name__}.")
    policy_type = config.get("type")
    if policy_type != POLICY_TYPE:
        if policy_type in PreTrainedConfig.get_known_choices():
            other = f"It is a {policy_type!r} config: load it with that policy's class (or LeRobot's make_policy)."
        else:
            other = f"Known policy types: {sorted(PreTrainedConfig.get_known_choices())}."
        raise CheckpointError(
            f'{path} has "type": {json.dumps(policy_type)}; an onestep_flow checkpoint needs "type": '
            f'"{POLICY_TYPE}". If the file was edited, set the field back. {other}'
        )
    check_known_fields(path, config)
    return config


# The last commit of this repository whose OneStepFlowConfig has the fields that later left it.
LAST_COMMIT_WITH_REMOVED_FIELDS = "12f442f"


def check_known_fields(path: Path, config: dict) -> None:
    """Refuse a config.json with fields `OneStepFlowConfig` no longer has (a checkpoint of an earlier version
    of the plugin), naming them, instead of draccus's error without the file."""
    from dataclasses import fields

    from .configuration_onestep_flow import OneStepFlowConfig

    unknown = sorted(set(config) - {f.name for f in fields(OneStepFlowConfig)} - {"type"})
    if unknown:
        raise CheckpointError(
            f"{path} has fields that this version of onestep_flow does not have: {unknown}. It was saved by an "
            "earlier version of the plugin, whose objective was set field by field (now one field, `objective`). "
            f"Load it with that version (commit {LAST_COMMIT_WITH_REMOVED_FIELDS} of lerobot-onestep), or retrain."
        )


def training_state_files(checkpoint_dir: Path) -> list[Path]:
    """The files of `checkpoint_dir`/training_state that lerobot-train reads at resume."""
    folder = Path(checkpoint_dir) / TRAINING_STATE_DIR
    return sorted(p for p in folder.iterdir() if p.suffix in (".json", ".safetensors")) if folder.is_dir() else []


def check_training_state(checkpoint_dir: Path) -> None:
    """Raise CheckpointError naming the first damaged file of a checkpoint's training_state/."""
    for path in training_state_files(checkpoint_dir):
        if path.suffix == ".json":
            read_json(path)
        else:
            check_safetensors(path)


def is_complete(checkpoint_dir: Path) -> bool:
    """Whether every file a resume reads from `checkpoint_dir` (a checkpoints/<step> folder) is sound."""
    model_dir = Path(checkpoint_dir) / PRETRAINED_MODEL_DIR
    try:
        read_json(model_dir / CONFIG_NAME)
        check_safetensors(model_dir / WEIGHTS_NAME)
        if not training_state_files(checkpoint_dir):
            return False
        check_training_state(checkpoint_dir)
    except (CheckpointError, OSError):
        return False
    return True


def earlier_checkpoint_hint(path: Path) -> str:
    """For a file inside <run>/checkpoints/<step>/, the command that resumes from the latest earlier
    complete checkpoint (or that there is none); empty for a file outside a run's checkpoints."""
    path = Path(path).absolute()
    step_dir = next((p for p in path.parents if p.parent.name == CHECKPOINTS_DIR), None)
    if step_dir is None:
        return ""
    current = step_dir.resolve().name  # `last` is a link to the newest step
    earlier = sorted(
        (p for p in step_dir.parent.iterdir() if p.name.isdigit() and current.isdigit() and int(p.name) < int(current)),
        key=lambda p: int(p.name),
        reverse=True,
    )
    for candidate in earlier:
        if is_complete(candidate):
            config = candidate / PRETRAINED_MODEL_DIR / "train_config.json"
            return (
                f" The latest earlier complete checkpoint is {candidate}: resume from it with "
                f"`lerobot-train --config_path={config} --resume=true`, or load its {PRETRAINED_MODEL_DIR}/."
            )
    return f" No earlier complete checkpoint in {step_dir.parent}: start the run again."


def resuming() -> bool:
    """Whether this process is `lerobot-train --resume=true` (LeRobot reads the flag from argv, too)."""
    return str(parser.parse_arg("resume")).lower() == "true"


def check_before_load(pretrained_name_or_path: str | Path, read_config: bool = True) -> Path | None:
    """Checks run by `OneStepFlowPolicy.from_pretrained` on a local checkpoint folder; returns its config.json.

    `read_config` is False when the caller passes the config (LeRobot's make_policy does), since
    config.json is then not read.

    When lerobot-train resumes, the training_state/ next to the folder is checked too: LeRobot reads
    it only after building the policy and the optimizer, and its errors do not name the file.
    """
    folder = Path(pretrained_name_or_path)
    if not folder.is_dir():
        return None  # a Hub repo id: LeRobot downloads, then the same checks apply to the weights
    config_file = folder / CONFIG_NAME
    if read_config and config_file.is_file():
        check_config_file(config_file)
    if folder.name == PRETRAINED_MODEL_DIR and resuming():
        check_safetensors(folder / WEIGHTS_NAME)
        check_training_state(folder.parent)
    return config_file
