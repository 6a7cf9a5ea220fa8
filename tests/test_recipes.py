"""The synthetic recipe screen: its commitment metric and a short run of each named recipe."""

from __future__ import annotations

import pytest
import torch

from lerobot_onestep.bench import recipes
from lerobot_onestep.configuration_onestep_flow import PAPER_LOSS_OBJECTIVE, PAPER_OBJECTIVE


def test_commitment_counts_mode_chunks_and_not_their_blend() -> None:
    obs, actions = recipes.synthetic_batch(64, torch.Generator().manual_seed(0))
    assert recipes.mode_commitment(actions, obs) == 1.0
    offset = 0.1 * obs[:, -1, :2][:, None, :]
    mirrored = recipes.MODE.clone()
    mirrored[:, 0] *= -1
    blend = 0.5 * (recipes.MODE + mirrored) + offset
    assert recipes.mode_commitment(blend, obs) == 0.0


@pytest.mark.parametrize("name", ["paper", "flowmap_shared_noise_cfm"])
def test_each_recipe_trains_and_reports_its_curve(name: str) -> None:
    curve = recipes.run_recipe(recipes.RECIPES[name], steps=4, n_points=2)
    assert [p["step"] for p in curve] == [2, 4]
    assert all(0.0 <= p["commitment_1nfe"] <= 1.0 and 0.0 <= p["commitment_10nfe"] <= 1.0 for p in curve)
    if name == "flowmap_shared_noise_cfm":
        assert "cfm_hinge_active_frac" in curve[-1]


def test_unknown_recipe_is_refused(capsys) -> None:
    with pytest.raises(SystemExit):
        recipes.main(["--recipes", "paper,bogus", "--steps", "2"])
    assert "bogus" in capsys.readouterr().err


def test_the_screens_paper_recipe_is_the_papers_objective_less_its_schedule() -> None:
    assert recipes.PAPER == PAPER_LOSS_OBJECTIVE
    assert PAPER_LOSS_OBJECTIVE == {k: v for k, v in PAPER_OBJECTIVE.items() if k != "scheduler_type"}
    assert set(PAPER_OBJECTIVE) - set(PAPER_LOSS_OBJECTIVE) == {"scheduler_type"}
