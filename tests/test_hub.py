"""Hub sharing: the pushed model card and files, offline loading by repo id and revision, strict loads.

Nothing here reaches the network: `HfApi.create_repo`/`upload_folder` are replaced by a fake Hub that
keeps each repo's uploaded files in a folder, loads read a real huggingface_hub cache layout built in
a temp dir under HF_HUB_OFFLINE, and every socket connection fails the test.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import socket
from pathlib import Path
from types import SimpleNamespace

import huggingface_hub
import pytest
import torch
from huggingface_hub import HfApi, ModelCard
from huggingface_hub.utils import filter_repo_objects
from safetensors.torch import load_file, save_file

from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from lerobot_onestep import OneStepFlowConfig, hub
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy

from conftest import ACTION_DIM, STATE_DIM, TINY_MODEL, write_dataset

REPO_ID = "user/onestep-test"
CARD_SECTIONS = ("## Method", "## Configuration", "## Training data", "## Benchmarks", "## How to use", "## Citation")
UPLOADABLE_SUFFIXES = {".safetensors", ".json", ".md"}


def small_config(**overrides) -> OneStepFlowConfig:
    return OneStepFlowConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        **{**TINY_MODEL, **overrides},
    )


def small_policy(seed: int = 0, **overrides) -> OneStepFlowPolicy:
    torch.manual_seed(seed)
    return OneStepFlowPolicy(small_config(**overrides))


def state_stats(offset: float = 0.0) -> dict:
    return {
        "observation.state": {"min": torch.full((STATE_DIM,), -2.0 + offset), "max": torch.full((STATE_DIM,), 2.0 + offset)},
        "action": {"min": torch.full((ACTION_DIM,), -1.0 + offset), "max": torch.full((ACTION_DIM,), 3.0 + offset)},
    }


def save_checkpoint(policy: OneStepFlowPolicy, folder: Path, stats: dict) -> Path:
    """What a pretrained_model folder holds: config, weights and both processors."""
    policy.save_pretrained(folder)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=stats)
    preprocessor.save_pretrained(folder)
    postprocessor.save_pretrained(folder)
    return folder


def write_hub_cache(cache: Path, repo_id: str, revisions: dict[str, Path]) -> dict[str, str]:
    """Lay out {branch: folder} as huggingface_hub's cache does after downloading each branch.

    models--<owner>--<name>/blobs/<sha256> holds the contents, snapshots/<commit>/<file> links to them
    and refs/<branch> names the commit. Returns {branch: commit}.
    """
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    commits = {}
    for branch, folder in revisions.items():
        files = sorted(p for p in folder.rglob("*") if p.is_file())
        digest = hashlib.sha1(branch.encode())
        for path in files:
            digest.update(path.read_bytes())
        commit = digest.hexdigest()
        for path in files:
            data = path.read_bytes()
            blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
            blob.parent.mkdir(parents=True, exist_ok=True)
            blob.write_bytes(data)
            link = repo / "snapshots" / commit / path.relative_to(folder)
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(os.path.relpath(blob, link.parent))
        ref = repo / "refs" / branch
        ref.parent.mkdir(parents=True, exist_ok=True)
        ref.write_text(commit)
        commits[branch] = commit
    return commits


def assert_same_weights(policy: OneStepFlowPolicy, weights: dict[str, torch.Tensor]) -> None:
    state = policy.state_dict()
    assert set(state) == set(weights)
    for key, value in weights.items():
        assert torch.equal(state[key], value), key


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError(f"test tried to open a network connection: {args}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.fixture
def hub_cache(tmp_path, monkeypatch) -> Path:
    """An empty huggingface_hub cache, used offline (constants are read at call time, not import)."""
    cache = tmp_path / "hf_cache"
    cache.mkdir()
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    return cache


@pytest.fixture
def fake_hub(tmp_path, monkeypatch) -> Path:
    """Replace HfApi's repo creation and upload: each repo's files land in `<fake_hub>/<repo_id>/`.

    Uploads are filtered with huggingface_hub's own `filter_repo_objects`, as the real upload is, so the
    folder holds exactly the files a real push would send.
    """
    remote = tmp_path / "fake_hub"

    def create_repo(self, repo_id, **kwargs):
        (remote / repo_id).mkdir(parents=True, exist_ok=True)
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs):
        folder = Path(folder_path)
        relative = [p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()]
        for name in filter_repo_objects(relative, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns):
            target = remote / repo_id / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(folder / name, target)
        url = f"https://huggingface.co/{repo_id}"
        return SimpleNamespace(repo_url=SimpleNamespace(url=url), commit_url=url, oid="0" * 40)

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    return remote


# ========= push_to_hub and the model card =========


def test_push_model_to_hub_uploads_card_weights_and_configs_only(tmp_path, fake_hub, hub_cache, monkeypatch):
    dataset_root = write_dataset(tmp_path / "dataset", n_episodes=2, length=12, with_image=False)
    dataset_meta = LeRobotDatasetMetadata("local/onestep_test", root=dataset_root)
    policy = small_policy(seed=0, repo_id=REPO_ID, tags=["so101", "pick-place"])
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="user/pick_place"), policy=policy.config, steps=1234, batch_size=16
    )
    save_weights = OneStepFlowPolicy._save_pretrained

    def save_with_strays(self, save_directory, state_dict=None):
        # Files a user or a future save might leave next to the weights; a push must not send them.
        save_weights(self, save_directory, state_dict=state_dict)
        torch.save(self.state_dict(), save_directory / "pytorch_model.bin")
        (save_directory / "train.log").write_text("log")
        (save_directory / "model.safetensors.tmp").write_bytes(b"partial")

    monkeypatch.setattr(OneStepFlowPolicy, "_save_pretrained", save_with_strays)

    # What lerobot-train does at the end of a run with --policy.push_to_hub=true.
    policy.push_model_to_hub(cfg, dataset_meta=dataset_meta)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=state_stats())
    preprocessor.push_to_hub(REPO_ID)
    postprocessor.push_to_hub(REPO_ID)

    pushed = fake_hub / REPO_ID
    names = sorted(p.name for p in pushed.iterdir())
    assert {"README.md", "config.json", "model.safetensors", "train_config.json"} <= set(names)
    assert {"policy_preprocessor.json", "policy_postprocessor.json"} <= set(names)
    assert {Path(n).suffix for n in names} <= UPLOADABLE_SUFFIXES, names
    assert not {"pytorch_model.bin", "train.log", "model.safetensors.tmp"} & set(names)
    assert_same_weights(policy, load_file(pushed / "model.safetensors"))

    card = ModelCard.load(pushed / "README.md")
    assert card.data.license == "apache-2.0"
    assert card.data.library_name == "lerobot"
    assert card.data.pipeline_tag == "robotics"
    assert card.data.datasets == ["user/pick_place"]
    assert card.data.tags[:3] == ["lerobot", "onestep_flow", "robotics"]
    assert {"so101", "pick-place"} <= set(card.data.tags)
    text = card.text
    positions = [text.index(section) for section in CARD_SECTIONS]
    assert positions == sorted(positions), "sections out of order"
    for expected in (
        "RCAF", "DTFC", "CFM", "one network call per action chunk",
        "2 layers (`n_layers`)", "width 32 (`dim_model`)",
        "| `n_obs_steps` | 2 |", "| `horizon` (H) | 16 |", "| `n_action_steps` | 8 |",
        "| `num_inference_steps` (NFE) | 1 |", "| `anchor_ratio` (rho) | 0.2 |", "| `cfm_margin` (m) | 0.4 |",
        "[`user/pick_place`](https://huggingface.co/datasets/user/pick_place)",
        f"- Episodes: {dataset_meta.total_episodes}", f"- Frames: {dataset_meta.total_frames}",
        "- Training steps: 1234", "- Batch size: 16",
        "lerobot-rollout", f"--policy.path={REPO_ID}", f'from_pretrained("{REPO_ID}")',
        "@misc{", f"title  = {{{hub.PAPER_TITLE}}}", "Chen, Yuran and Cai, Xinye and Gong, Zhonglin and Huang, Yang",
    ):
        assert expected in text, expected
    assert hub.NO_BENCHMARKS in text  # no figures were given for this checkpoint

    # The pushed repo loads back by repo id, offline, through the Hub cache.
    write_hub_cache(hub_cache, REPO_ID, {"main": pushed})
    loaded = get_policy_class("onestep_flow").from_pretrained(REPO_ID)
    assert_same_weights(loaded, policy.state_dict())
    make_pre_post_processors(loaded.config, pretrained_path=REPO_ID)


def test_card_benchmark_figures_come_from_arguments_only_and_the_card_says_where_the_reference_ones_are():
    config = small_config()
    text = hub.make_model_card(config, "user/data").text
    assert hub.NO_BENCHMARKS in text
    benchmarks_part = text[text.index("## Benchmarks") : text.index("## How to use")]
    assert "|" not in benchmarks_part

    given = hub.make_model_card(config, "user/data", benchmarks={"push-v3": {"success (1 NFE)": 0.82}}).text
    assert "Figures measured on this checkpoint" in given
    assert "| `push-v3.success (1 NFE)` | 0.82 |" in given
    assert hub.NO_BENCHMARKS not in given

    # The checkout's docs/bench_results are not embedded (a wheel has none): the card says where they are.
    assert (Path(hub.__file__).parents[1] / "docs" / "bench_results").is_dir()
    assert hub.REFERENCE_FIGURES in text and "docs/benchmarks.md" in text


def _method_part(config: OneStepFlowConfig) -> str:
    text = hub.make_model_card(config, "user/data").text
    return text[text.index("## Method") : text.index("## Training data")]


def test_card_describes_the_objective_the_checkpoint_was_trained_with():
    paper = _method_part(small_config(objective="paper"))
    assert "the paper's objective" in paper and "`objective=paper`" in paper
    assert "long-span prediction" in paper and "2-step recursive tail" in paper and "squared error" in paper
    assert "energy score" not in paper and "default objective" not in paper
    default = _method_part(small_config())
    assert "default objective" in default and "`objective=default`" in default
    assert "distillation form" in default and "10 Euler steps" in default and "absolute error" in default
    assert "500-step warm-up" in default and "8 noise draws" in default and "energy score" in default
    assert "long-span prediction" not in default
    assert "ManiFlow's consistency target" in _method_part(small_config(objective="maniflow"))
    fm = _method_part(small_config(objective="flow_matching"))
    assert "plain conditional flow matching" in fm and "dt=0" in fm
    ablated = _method_part(small_config(objective="paper", use_dtfc=False))
    assert "with DTFC disabled" in ablated
    card = hub.make_model_card(small_config(objective="paper"), "user/data").text
    assert "| `objective` | paper |" in card and "| `tail_steps` (N) | 2 |" in card
    # Where the consistency target's teacher came from: the EMA or a frozen checkpoint.
    assert "frozen" not in default
    assert "two-stage distillation, `teacher_path`" in _method_part(small_config(teacher_path="outputs/train/fm"))


def test_card_is_built_offline_without_validation(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("ModelCard.validate posts the card to the Hub")

    monkeypatch.setattr(ModelCard, "validate", refuse)
    card = small_policy().generate_model_card("user/data", "onestep_flow", "mit", ["extra"])
    assert card.data.license == "mit"
    assert card.data.tags == ["lerobot", "onestep_flow", "robotics", "extra"]


# ========= loading from the Hub cache =========


def test_from_pretrained_by_repo_id_and_revision_offline(tmp_path, hub_cache):
    main = small_policy(seed=0)
    retrained = small_policy(seed=1)
    commits = write_hub_cache(
        hub_cache,
        REPO_ID,
        {
            "main": save_checkpoint(main, tmp_path / "main", state_stats(0.0)),
            "retrained": save_checkpoint(retrained, tmp_path / "retrained", state_stats(1.0)),
        },
    )
    policy_class = get_policy_class("onestep_flow")
    main_weights, retrained_weights = main.state_dict(), retrained.state_dict()
    assert any(not torch.equal(main_weights[k], retrained_weights[k]) for k in main_weights)

    assert_same_weights(policy_class.from_pretrained(REPO_ID), main_weights)
    assert_same_weights(policy_class.from_pretrained(REPO_ID, revision="retrained"), retrained_weights)
    assert_same_weights(policy_class.from_pretrained(REPO_ID, revision=commits["retrained"]), retrained_weights)

    # Each revision's processors carry its own statistics: min-max maps [min, max] to [-1, 1].
    state = torch.zeros(1, STATE_DIM)
    for revision, offset in ((None, 0.0), ("retrained", 1.0)):
        preprocessor, postprocessor = make_pre_post_processors(
            main.config, pretrained_path=REPO_ID, pretrained_revision=revision
        )
        normalised = preprocessor({"observation.state": state})["observation.state"]
        torch.testing.assert_close(normalised, torch.full((1, STATE_DIM), 2 * (2.0 - offset) / 4.0 - 1))
        action = postprocessor(torch.zeros(1, ACTION_DIM))
        torch.testing.assert_close(action, torch.full((1, ACTION_DIM), 1.0 + offset))


def corrupt_drop_key(folder: Path) -> None:
    weights = load_file(folder / "model.safetensors")
    weights.pop(sorted(weights)[0])
    save_file(weights, folder / "model.safetensors")


def corrupt_extra_key(folder: Path) -> None:
    weights = load_file(folder / "model.safetensors")
    weights["model.leftover.weight"] = torch.zeros(2)
    save_file(weights, folder / "model.safetensors")


def corrupt_config_width(folder: Path) -> None:
    config = json.loads((folder / "config.json").read_text())
    config["dim_model"] = 64  # the weights are 32 wide
    (folder / "config.json").write_text(json.dumps(config))


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [(corrupt_drop_key, "missing 1"), (corrupt_extra_key, "unexpected 1"), (corrupt_config_width, "shape mismatches")],
)
def test_from_pretrained_rejects_weights_that_do_not_match_the_config(tmp_path, hub_cache, corrupt, message):
    folder = tmp_path / "repo"
    small_policy().save_pretrained(folder)
    corrupt(folder)
    write_hub_cache(hub_cache, REPO_ID, {"main": folder})
    with pytest.raises(ValueError, match=f"does not match its onestep_flow config: .*{message}"):
        get_policy_class("onestep_flow").from_pretrained(REPO_ID)


class _Tripwire:
    """A pickle that, if anything unpickles it, creates `path` (and so proves it was loaded)."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (Path.touch, (Path(self.path),))


@pytest.fixture
def pickle_only_repo(tmp_path, hub_cache, monkeypatch) -> tuple[Path, Path]:
    """A repo with config.json and a booby-trapped pytorch_model.bin but no model.safetensors, in the
    Hub cache and on disk; every pickle loader fails the test. Returns (folder, tripwire)."""
    folder = tmp_path / "repo"
    small_policy().save_pretrained(folder)
    (folder / "model.safetensors").unlink()
    tripwire = tmp_path / "unpickled"
    with open(folder / "pytorch_model.bin", "wb") as f:
        pickle.dump(_Tripwire(tripwire), f)

    def refuse(*args, **kwargs):
        raise AssertionError("a checkpoint loader reached for pickle")

    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    write_hub_cache(hub_cache, REPO_ID, {"main": folder})
    return folder, tripwire


def test_pickle_only_repo_fails_and_is_never_unpickled(pickle_only_repo):
    folder, tripwire = pickle_only_repo
    policy_class = get_policy_class("onestep_flow")
    with pytest.raises(FileNotFoundError):
        policy_class.from_pretrained(REPO_ID)
    with pytest.raises(ValueError, match="model.safetensors"):
        policy_class.from_pretrained(folder)  # the same folder on disk
    assert not tripwire.exists()


def test_pickle_only_repo_error_names_the_missing_safetensors(pickle_only_repo):
    with pytest.raises(FileNotFoundError, match=f"model.safetensors.*{REPO_ID}|{REPO_ID}.*model.safetensors"):
        get_policy_class("onestep_flow").from_pretrained(REPO_ID)


def test_a_checkpoint_saved_with_the_papers_objective_keeps_it_whatever_the_defaults(tmp_path):
    # The objective is saved in config.json, so loading (or resuming) trains and acts with the objective it was
    # saved with, not today's defaults.
    saved = small_policy(objective="paper", recursive_steps=3)
    saved.save_pretrained(tmp_path)
    written = json.loads((tmp_path / "config.json").read_text())
    assert (written["objective"], written["recursive_steps"]) == ("paper", 3)
    loaded = OneStepFlowPolicy.from_pretrained(tmp_path).config
    assert (loaded.objective, loaded.tail_steps, loaded.recipe.anchor) == ("paper", 3, "data")
    assert OneStepFlowConfig().objective != loaded.objective
