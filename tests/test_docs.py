"""The docs site: `mkdocs build --strict` succeeds and the generated configuration page matches the code."""

from __future__ import annotations

import dataclasses
import enum
import html
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_onestep import OneStepFlowConfig

ROOT = Path(__file__).resolve().parents[1]
PAGES = ("index", "quickstart", "method", "configuration", "benchmarks", "so101")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"), "-d", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    if proc.returncode != 0:
        pytest.fail(f"mkdocs build --strict failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return out


def table_rows(page: Path) -> dict[str, list[str]]:
    """{first cell: cells} of every table row of a built page, as plain text."""
    rows = {}
    for row in re.findall(r"<tr>(.*?)</tr>", page.read_text(encoding="utf-8"), flags=re.DOTALL):
        cells = [html.unescape(re.sub(r"<[^>]+>", "", c)).strip() for c in re.findall(r"<td>(.*?)</td>", row, re.DOTALL)]
        if cells:
            rows[cells[0]] = cells
    return rows


def test_every_page_of_the_nav_is_built(site):
    for page in PAGES:
        path = site / ("index.html" if page == "index" else f"{page}/index.html")
        assert path.is_file(), page
    assert not (site / "hooks").exists(), "the build hooks are not pages"


def test_configuration_page_lists_every_field_with_its_default(site):
    rows = table_rows(site / "configuration" / "index.html")
    for field in dataclasses.fields(OneStepFlowConfig):
        assert field.name in rows, f"configuration page lacks {field.name}"
        name, type_name, default, description = rows[field.name]
        value = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        if isinstance(value, dict):
            for key, mode in value.items():
                shown = mode.value if isinstance(mode, enum.Enum) else mode
                assert f"{key!r}: {shown!r}" in default, (field.name, default)
        else:
            assert default == repr(value), (field.name, default)
    # The descriptions are the config's Args: docstring, e.g.:
    assert "rho, the anchor step's share of the span (Eq. 7)" in rows["anchor_ratio"][3]
    assert rows["crop_shape"][1] == "tuple[int, int] | None"


def load_hook(name: str):
    spec = importlib.util.spec_from_file_location(f"docs_hook_{name}", ROOT / "docs" / "hooks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_included_readme_keeps_code_and_rewrites_links_outside_the_site(tmp_path):
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")
    includes = load_hook("includes")
    (tmp_path / "examples" / "so101").mkdir(parents=True)
    (tmp_path / "examples" / "so101" / "README.md").write_text(
        "# SO-101\n\nSee [the config](config.yaml), [the README](../../README.md) and "
        "[LeRobot](https://github.com/huggingface/lerobot).\n\n```bash\n# a shell comment\nmake demo\n```\n"
    )
    text = includes.include(tmp_path, "examples/so101/README.md")
    assert text.startswith("## SO-101")
    assert "the config (`examples/so101/config.yaml`)" in text
    assert "the README (`README.md`)" in text
    assert "[LeRobot](https://github.com/huggingface/lerobot)" in text
    assert "# a shell comment" in text.splitlines()
    assert "is not in this checkout yet" in includes.include(tmp_path, "examples/missing/README.md")


# ========= the Python snippets users copy =========

SNIPPET_PAGES = ("README.md", "docs/quickstart.md")
# The placeholders the snippets load from, replaced by the tiny checkpoint's folder.
REPO_PLACEHOLDERS = ("<user/policy_repo>", "<hf_user>/<policy_repo_id>")


def python_snippets(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.DOTALL | re.MULTILINE)


def run_snippet(snippet: str, checkpoint: Path, cwd: Path) -> subprocess.CompletedProcess:
    """Run a snippet as a user would paste it: a fresh interpreter, nothing imported beforehand."""
    code = snippet
    for placeholder in REPO_PLACEHOLDERS:
        code = code.replace(placeholder, str(checkpoint))
    code += "\nprint('SNIPPET-DONE', 'action' in dir() and tuple(action.shape))\n"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def card_snippets() -> list[str]:
    from lerobot_onestep.hub import make_model_card

    from conftest import ACTION_DIM, IMAGE_SHAPE, STATE_DIM
    from lerobot.configs.types import FeatureType, PolicyFeature

    config = OneStepFlowConfig(
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
            "observation.images.top": PolicyFeature(FeatureType.VISUAL, IMAGE_SHAPE),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
    )
    return python_snippets(make_model_card(config, None).text)


def test_pages_and_card_have_the_load_snippet():
    quickstart = python_snippets((ROOT / "docs" / "quickstart.md").read_text())
    assert any("from_pretrained" in snippet for snippet in quickstart)
    assert any("from_pretrained" in snippet for snippet in card_snippets())


@pytest.mark.parametrize(
    "source, index",
    [
        *[(page, i) for page in SNIPPET_PAGES for i in range(len(python_snippets((ROOT / page).read_text())))],
        *[("model card", i) for i in range(len(card_snippets()))],
    ],
)
def test_python_snippet_runs_in_a_fresh_interpreter(source, index, tiny_checkpoint, tmp_path):
    from conftest import ACTION_DIM

    snippets = card_snippets() if source == "model card" else python_snippets((ROOT / source).read_text())
    proc = run_snippet(snippets[index], tiny_checkpoint, tmp_path)
    assert proc.returncode == 0, f"{source} snippet {index} failed:\n{snippets[index]}\n{proc.stderr[-4000:]}"
    assert "SNIPPET-DONE" in proc.stdout
    if "select_action" in snippets[index]:
        assert f"SNIPPET-DONE (1, {ACTION_DIM})" in proc.stdout
