"""The distribution: LICENSE, what the sdist ships, and the built wheel installed in a fresh venv."""

import os
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import zipfile
from pathlib import Path

import pytest

from conftest import write_dataset

REPO = Path(__file__).resolve().parents[1]
SOURCES = ("lerobot_onestep", "lerobot_policy_onestep_flow.py", "pyproject.toml", "README.md", "LICENSE", "MANIFEST.in",
           "tests")


def test_license_is_the_apache_2_text_the_metadata_names():
    text = (REPO / "LICENSE").read_text()
    assert text.lstrip().startswith("Apache License\n                           Version 2.0, January 2004")
    assert "END OF TERMS AND CONDITIONS" in text
    pyproject = (REPO / "pyproject.toml").read_text()
    assert 'license = "Apache-2.0"' in pyproject and 'license-files = ["LICENSE"]' in pyproject


@pytest.fixture(scope="module")
def dists(tmp_path_factory):
    """The sdist and the wheel, built from a copy of the source (the checkout is left untouched)."""
    root = tmp_path_factory.mktemp("dist")
    src, out = root / "src", root / "out"
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            src.mkdir(exist_ok=True)
            shutil.copy(path, src / name)
    code = f"from setuptools import build_meta as b; b.build_sdist({str(out)!r}); b.build_wheel({str(out)!r})"
    proc = subprocess.run([sys.executable, "-c", code], cwd=src, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return next(out.glob("*.tar.gz")), next(out.glob("*.whl"))


@pytest.mark.slow
def test_sdist_ships_no_tests_and_both_ship_the_license(dists):
    sdist, wheel = dists
    names = tarfile.open(sdist).getnames()
    assert not [n for n in names if "/tests/" in n], "the sdist's tests could not run without the checkout"
    assert any(n.endswith("/LICENSE") for n in names)
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in zipfile.ZipFile(wheel).namelist())


INSIDE_VENV = """
import os, sys
from pathlib import Path
import lerobot_onestep
assert lerobot_onestep.__file__.startswith(sys.prefix), lerobot_onestep.__file__
sys.argv = ["lerobot-train", "--policy.type=onestep_flow", "--dataset.repo_id=local/onestep_test",
            "--dataset.root=" + os.environ["DATASET"], "--output_dir=run", "--steps=2", "--batch_size=8",
            "--num_workers=0", "--policy.device=cpu", "--policy.n_layers=1", "--policy.n_heads=2",
            "--policy.dim_model=32", "--wandb.enable=false"]
from lerobot.scripts.lerobot_train import main
main()
from lerobot_onestep import hub
from lerobot_onestep.modeling_onestep_flow import OneStepFlowPolicy
policy = OneStepFlowPolicy.from_pretrained("run/checkpoints/last/pretrained_model")
card = hub.make_model_card(policy.config, "local/onestep_test").text
assert hub.REFERENCE_FIGURES in card
print("loaded", type(policy).__module__, int(policy.optimizer_step), lerobot_onestep.__file__)
"""


@pytest.mark.slow
def test_wheel_in_a_fresh_venv_trains_and_loads_outside_the_source_tree(dists, tmp_path):
    _, wheel = dists
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    # LeRobot and torch come from this environment's site-packages (a .pth line, not a sitedir: the
    # editable install's finder there is not run), the plugin only from the wheel.
    site = Path(subprocess.check_output([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                                        text=True).strip())
    (site / "deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)],
                   check=True, timeout=300)
    work = tmp_path / "work"
    dataset = write_dataset(tmp_path / "ds", n_episodes=2, length=20, with_image=False)
    work.mkdir()
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "DATASET": str(dataset)}
    env.pop("PYTHONPATH", None)
    proc = subprocess.run([str(python), "-c", INSIDE_VENV], cwd=work, env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    last = proc.stdout.strip().splitlines()[-1].split()
    assert last[:3] == ["loaded", "lerobot_onestep.modeling_onestep_flow", "2"]
    assert last[3].startswith(str(site)) and not last[3].startswith(str(REPO))
