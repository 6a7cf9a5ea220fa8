"""The synthetic recipe screen: its commitment metric, a short run of each objective and its command line."""

from __future__ import annotations

import json

import pytest
import torch

from lerobot_onestep.bench import recipes


def test_commitment_counts_mode_chunks_and_not_their_blend() -> None:
    obs, actions = recipes.synthetic_batch(64, torch.Generator().manual_seed(0))
    assert recipes.mode_commitment(actions, obs) == 1.0
    offset = 0.1 * obs[:, -1, :2][:, None, :]
    mirrored = recipes.MODE.clone()
    mirrored[:, 0] *= -1
    blend = 0.5 * (recipes.MODE + mirrored) + offset
    assert recipes.mode_commitment(blend, obs) == 0.0


# What each recipe's training step logs, and what it must not: the objective the recipe names is the one trained.
LOGGED = {
    # Algorithm 4 as written: RCAF's residual form (xi), DTFC, CFM's hinge, no energy score.
    "paper": ({"loss_rcaf", "rcaf_xi_max", "loss_dtfc", "cfm_hinge_active_frac"}, {"loss_energy", "rcaf_anchor_gap_rms"}),
    # The distillation target (model anchor, direct form: no xi) and the energy score.
    "default": ({"loss_rcaf", "rcaf_anchor_gap_rms", "loss_energy", "loss_dtfc"}, {"rcaf_xi_max"}),
    "maniflow": ({"loss_maniflow", "loss_dtfc"}, {"loss_rcaf", "loss_energy"}),
    # Plain flow matching over the whole batch: no consistency part, no DTFC, no CFM.
    "flow_matching": ({"loss_flow"}, {"loss_rcaf", "loss_maniflow", "loss_dtfc", "cfm_hinge_active_frac"}),
}


def test_the_recipes_are_the_configs_objectives() -> None:
    assert set(recipes.RECIPES) == set(LOGGED)


@pytest.mark.parametrize("name", sorted(LOGGED))
def test_each_recipe_trains_its_objective_and_reports_its_curve(name: str) -> None:
    curve = recipes.run_recipe(recipes.RECIPES[name], steps=4, n_points=2)
    assert [p["step"] for p in curve] == [2, 4]
    assert all(0.0 <= p["commitment_1nfe"] <= 1.0 and 0.0 <= p["commitment_10nfe"] <= 1.0 for p in curve)
    logged, absent = LOGGED[name]
    assert logged <= set(curve[-1]), sorted(curve[-1])
    assert not absent & set(curve[-1]), sorted(curve[-1])


def test_command_line_writes_each_recipes_overrides_and_curve(tmp_path, capsys) -> None:
    path = tmp_path / "recipes.json"
    recipes.main(["--steps", "2", "--recipes", "paper,flow_matching", "--json", str(path)])
    written = json.loads(path.read_text())
    assert written["steps"] == 2 and list(written["recipes"]) == ["paper", "flow_matching"]
    assert written["recipes"]["paper"]["overrides"] == {"objective": "paper"}
    assert [p["step"] for p in written["recipes"]["flow_matching"]["curve"]] == [1, 2]
    table = capsys.readouterr().out
    assert "| paper |" in table and "| flow_matching |" in table


def test_unknown_recipe_is_refused(capsys) -> None:
    with pytest.raises(SystemExit):
        recipes.main(["--recipes", "paper,flowmap", "--steps", "2"])
    assert "flowmap" in capsys.readouterr().err
