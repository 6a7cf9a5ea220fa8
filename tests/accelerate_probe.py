"""lerobot-train with probes, for tests/test_multiprocess.py (run under `accelerate launch`).

Each rank dumps its policy's state dict after every `update()` (so the file holds the final state),
and records every `save_pretrained` call with the rank that made it.
"""

import os
import sys
from pathlib import Path

import torch

import lerobot_onestep.modeling_onestep_flow as modeling

PROBE = Path(os.environ["ONESTEP_PROBE_DIR"])
RANK = int(os.environ.get("RANK", "0"))
_update, _save = modeling.OneStepFlowPolicy.update, modeling.OneStepFlowPolicy.save_pretrained


def update(self):
    _update(self)
    state = {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}
    torch.save(state, PROBE / f"rank{RANK}.pt")


def save_pretrained(self, *args, **kwargs):
    with open(PROBE / "saves.txt", "a") as f:
        f.write(f"{RANK}\n")
    return _save(self, *args, **kwargs)


modeling.OneStepFlowPolicy.update = update
modeling.OneStepFlowPolicy.save_pretrained = save_pretrained

from lerobot.scripts.lerobot_train import main  # noqa: E402

sys.exit(main())
