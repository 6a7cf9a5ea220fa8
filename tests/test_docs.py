"""The docs: `mkdocs build --strict` succeeds, the generated configuration page matches the code, the pages
users read keep their shape, and every command they quote parses with today's CLI and config."""

from __future__ import annotations

import dataclasses
import enum
import html
import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_onestep import OneStepFlowConfig

ROOT = Path(__file__).resolve().parents[1]
PAGES = ("index", "quickstart", "method", "configuration", "benchmarks", "experiments", "so101")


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


@pytest.mark.slow
def test_every_page_of_the_nav_is_built(site):
    for page in PAGES:
        path = site / ("index.html" if page == "index" else f"{page}/index.html")
        assert path.is_file(), page
    assert not (site / "hooks").exists(), "the build hooks are not pages"


@pytest.mark.slow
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


# ========= the pages users read =========

PAPER_TITLE = (
    "High-Fidelity One-Step Generative Visuomotor Policy via Recursive Correction, Frequency Consistency, "
    "and Contrastive Flow Matching"
)
# A date stamp in a page that describes the released code ("2026-12-23", "since December 2026").
DATE_STAMP = re.compile(r"\b20\d\d-\d\d|\bsince (?:\d{4}|[A-Z][a-z]+ \d{1,2}|\d{1,2} [A-Z][a-z]+)")


def flat(text: str) -> str:
    """Text with markdown emphasis dropped and runs of whitespace (line breaks included) as one space."""
    return re.sub(r"\s+", " ", text.replace("*", ""))


def test_readme_first_screen():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250, "README.md is over 250 lines"
    assert PAPER_TITLE in flat(text), "README.md does not name the paper"
    for target in ("docs/quickstart.md", "examples/so101/README.md", "docs/so101.md", "docs/benchmarks.md",
                   "docs/method.md"):
        assert f"]({target}" in text, f"README.md does not link {target}"
    assert "make demo" in text and "make test" in text
    assert not DATE_STAMP.search(text), DATE_STAMP.search(text).group(0)


@pytest.mark.parametrize("page", ["docs/quickstart.md", "docs/so101.md", "docs/index.md", "examples/so101/README.md"])
def test_user_pages_carry_no_date_stamp(page):
    match = DATE_STAMP.search((ROOT / page).read_text(encoding="utf-8"))
    assert match is None, f"{page}: {match.group(0)!r}"


def markdown_tables(text: str) -> list[tuple[int, list[str]]]:
    """(line number, lines) of every markdown table outside code blocks."""
    tables, current, start, in_code = [], [], 0, False
    for number, line in enumerate(text.splitlines()):
        if line.startswith("```"):
            in_code = not in_code
        if not in_code and line.startswith("|"):
            if not current:
                start = number
            current.append(line)
        elif current:
            tables.append((start, current))
            current = []
    if current:
        tables.append((start, current))
    return tables


def test_benchmarks_page_opens_with_the_headline_table():
    text = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) <= 400, "docs/benchmarks.md is over 400 lines"
    assert not DATE_STAMP.search(text), DATE_STAMP.search(text).group(0)
    start, table = markdown_tables(text)[0]
    headings_before = [line for line in lines[:start] if line.startswith("## ")]
    assert len(headings_before) == 1, "the headline table is not the first thing under the first section"
    header = table[0]
    for method in ("onestep_flow", "onestep_flow_paper", "fm10", "fm1", "act", "diffusion"):
        assert f"`{method}" in header, f"the headline table has no {method} column"
    tasks = [row.split("|")[1].strip() for row in table[2:]]
    for task in ("push-v3", "assembly-v3", "pick-place-v3", "so101-pick-place", "pointmass-bimodal",
                 "reach-wall-v3-multiroute"):
        assert any(cell.startswith(task) for cell in tasks), f"the headline table has no {task} row"
    assert "experiments.md" in text and (ROOT / "docs" / "experiments.md").is_file()


def test_package_sources_carry_no_date_stamp():
    stamped = [
        f"{path.relative_to(ROOT)}:{number}"
        for path in sorted((ROOT / "lerobot_onestep").rglob("*.py"))
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if "2026-" in line
    ]
    assert not stamped, f"date stamps in the package: {stamped}"


# ========= the commands users copy =========

COMMAND_PAGES = sorted(
    [ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "examples").rglob("*.md")]
)
# A code block that opens with "# at commit <hash>" quotes a removed variant, to be run in a checkout of that commit.
OLD_COMMIT_MARK = re.compile(r"# at commit [0-9a-f]{7,40}\b")


def shell_blocks(text: str) -> list[str]:
    """The body of every fenced code block that is not Python or YAML."""
    blocks = re.findall(r"^```([a-z]*)\n(.*?)^```", text, flags=re.DOTALL | re.MULTILINE)
    return [body for lang, body in blocks if lang not in ("python", "yaml", "json", "bibtex")]


def shell_commands(block: str) -> list[list[str]]:
    """The commands of a shell block as argument lists: continuations joined, comments dropped."""
    commands = []
    for line in block.replace("\\\n", " ").splitlines():
        try:
            words = shlex.split(line, comments=True)
        except ValueError:
            continue
        if words:
            commands.append(words)
    return commands


def quoted_commands(program: str) -> list[tuple[str, list[str]]]:
    """(where, arguments after `program`) of every `program ...` command in the pages' code blocks."""
    found = []
    for page in COMMAND_PAGES:
        for block in shell_blocks(page.read_text(encoding="utf-8")):
            if OLD_COMMIT_MARK.match(block):
                assert page.name == "experiments.md", f"{page}: only the experiments record quotes old commits"
                continue
            for words in shell_commands(block):
                if program in words:
                    args = words[words.index(program) + 1:]
                    found.append((f"{page.relative_to(ROOT)}: {' '.join(words)[:160]}", args))
    return found


BENCH_COMMANDS = [(where, args) for where, args in quoted_commands("lerobot-onestep") if args[:2] == ["bench", "success"]]
TRAIN_COMMANDS = [
    (where, args) for where, args in quoted_commands("lerobot-train") if "--policy.type=onestep_flow" in args
]


def policy_flags(args: list[str]) -> list[str]:
    """The `--policy.<field>=<value>` flags of a lerobot-train command as draccus flags of the policy config."""
    flags = []
    for arg in args:
        if arg.startswith("--policy.") and "=" in arg and not arg.startswith("--policy.type="):
            flags.append("--" + arg.removeprefix("--policy."))
    return flags


def parse_policy_flags(where: str, flags: list[str]) -> None:
    import draccus

    try:
        draccus.parse(OneStepFlowConfig, args=flags)
    except SystemExit as err:  # draccus's argparse exits on an unknown or malformed flag
        pytest.fail(f"{where}: OneStepFlowConfig does not take {flags} (exit {err.code})")


def test_the_pages_quote_commands():
    assert len(BENCH_COMMANDS) >= 10 and len(TRAIN_COMMANDS) >= 5


@pytest.mark.parametrize("where, args", BENCH_COMMANDS, ids=[where[:80] for where, _ in BENCH_COMMANDS])
def test_bench_success_command_parses(where, args):
    from lerobot_onestep.cli import build_parser
    from lerobot_onestep.sim.methods import resolve_method

    try:
        parsed = build_parser().parse_args(args)
    except SystemExit as err:
        pytest.fail(f"{where}: lerobot-onestep refuses its arguments (exit {err.code})")
    methods = [resolve_method(name, parsed.size) for name in parsed.methods.split(",") if name.strip()]
    assert methods, where
    if any(method.policy_type == "onestep_flow" for method in methods):
        parse_policy_flags(where, policy_flags(parsed.train_arg))


@pytest.mark.parametrize("where, args", TRAIN_COMMANDS, ids=[where[:80] for where, _ in TRAIN_COMMANDS])
def test_lerobot_train_command_policy_flags_parse(where, args):
    parse_policy_flags(where, policy_flags(args))


def test_a_removed_flag_fails_the_command_check():
    with pytest.raises(pytest.fail.Exception):
        parse_policy_flags("a removed flag", ["--energy_weight=0"])
