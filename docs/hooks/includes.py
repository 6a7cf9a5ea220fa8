"""MkDocs hook: fill `<!-- include: PATH -->` and `<!-- citation -->` markers in the docs pages.

`<!-- include: examples/so101/README.md -->` inserts a repository file (path relative to mkdocs.yml)
that lives outside docs/. Its headings move one level down under the page's title, and its relative
links, which point at files next to it rather than at pages of this site, become plain repository
paths. When the file does not exist yet, the marker becomes a note naming it, so the build does not
depend on it. `<!-- citation -->` becomes the paper's BibTeX entry from `lerobot_onestep.hub`, the
one the model cards carry.
"""

from __future__ import annotations

import posixpath
import re
from pathlib import Path

INCLUDE = re.compile(r"<!--\s*include:\s*(\S+)\s*-->")
CITATION = re.compile(r"<!--\s*citation\s*-->")
LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"\s*(```|~~~)")
EXTERNAL = re.compile(r"^(?:[a-z][a-z0-9+.-]*:|#|/)", re.IGNORECASE)


def on_page_markdown(markdown, page, config, files):
    root = Path(config.config_file_path).parent
    markdown = INCLUDE.sub(lambda m: include(root, m.group(1)), markdown)
    if CITATION.search(markdown):
        from lerobot_onestep.hub import PAPER_BIBTEX

        markdown = CITATION.sub(lambda _: f"```bibtex\n{PAPER_BIBTEX}\n```", markdown)
    return markdown


def include(root: Path, relative: str) -> str:
    path = root / relative
    if not path.is_file():
        return f"!!! note\n    `{relative}` is not in this checkout yet; this page shows it once it is."
    folder = posixpath.dirname(relative)
    lines = []
    in_code = False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line):
            in_code = not in_code
        elif not in_code:
            if line.startswith("#"):
                line = "#" + line  # one level below the including page's title
            line = LINK.sub(lambda m: repository_path(m, folder), line)
        lines.append(line)
    return "\n".join(lines)


def repository_path(match: re.Match, folder: str) -> str:
    """A link relative to the included file, as text naming the repository path it points at."""
    bang, text, target = match.groups()
    if EXTERNAL.match(target):
        return match.group(0)
    path = posixpath.normpath(posixpath.join(folder, target.split("#")[0]))
    label = f"image {text}" if bang else text
    return f"{label} (`{path}`)" if label and label != path else f"`{path}`"
