"""The project's own docs hold together: every `docs/<page>.md, <Section>` the code cites, every
link and every repository path that README.md and docs/ name, exists."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]
CODE_DIRS = ("harvest_tasks", "flows", "bench", "storage_schemas", "deploy", "tests")
# `docs/method.md, Personalisation)`: the section runs to the next punctuation (it may follow a line break).
CITATION = re.compile(r"docs/([\w-]+\.md),\s+([A-Za-z][\w -]*?)\s*(?=[().;:,`]|$)", re.MULTILINE)
LINK = re.compile(r"\]\(([^)\s]+)\)")
REPO_PATH = re.compile(r"`((?:harvest_tasks|flows|bench|tests|storage_schemas|deploy|docs)/[\w./-]*)`")


def headings(page: Path) -> list[str]:
    """The text of every markdown heading of `page`, outside code blocks."""
    found, in_code = [], False
    for line in page.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            in_code = not in_code
        elif not in_code and re.match(r"#{1,6} ", line):
            found.append(line.lstrip("#").strip())
    return found


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lowercase, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def test_citation_pattern_reads_the_section():
    text = "see docs/method.md, Personalisation) and docs/formats.md,\n    Heatmap convention: the affine"
    assert CITATION.findall(text) == [("method.md", "Personalisation"), ("formats.md", "Heatmap convention")]


def test_anchor_follows_github():
    assert anchor("Marginals, mean and covariance") == "marginals-mean-and-covariance"
    assert anchor("Sum-product on the tree") == "sum-product-on-the-tree"


def test_docs_exist():
    assert {p.name for p in DOCS.glob("*.md")} >= {"architecture.md", "formats.md", "method.md"}


def test_every_cited_section_exists():
    missing = []
    for folder in CODE_DIRS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for page, section in CITATION.findall(path.read_text(encoding="utf-8")):
                target = DOCS / page
                if not target.is_file() or section not in headings(target):
                    missing.append(f"{path.relative_to(ROOT)}: docs/{page}, {section}")
    assert missing == []


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_resolves(page):
    broken = []
    for target in LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+://", target):
            continue
        path, _, fragment = target.partition("#")
        resolved = (page.parent / path) if path else page
        if not resolved.exists():
            broken.append(target)
        elif fragment and resolved.suffix == ".md" and fragment not in {anchor(h) for h in headings(resolved)}:
            broken.append(target)
    assert broken == []


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_named_path_exists(page):
    missing = [p for p in REPO_PATH.findall(page.read_text(encoding="utf-8")) if not (ROOT / p.rstrip("/")).exists()]
    assert missing == []


def toml_blocks(page: Path) -> list[str]:
    return re.findall(r"```toml\n(.*?)```", page.read_text(encoding="utf-8"), re.DOTALL)


def test_documented_pipeline_config_is_the_default(tmp_path):
    from storage_schemas.configs import PipelineConfig, load_config

    documented = [block for block in toml_blocks(DOCS / "formats.md") if "[fusion]" in block]
    assert len(documented) == 1
    (tmp_path / "config.toml").write_text(documented[0])
    assert load_config(tmp_path / "config.toml") == PipelineConfig()


def test_documented_session_toml_is_valid():
    import tomllib

    from storage_schemas.manifest import SessionManifest

    documented = [block for block in toml_blocks(DOCS / "formats.md") if "session_id" in block]
    assert len(documented) == 1
    manifest = SessionManifest.model_validate(tomllib.loads(documented[0]))
    assert manifest.cameras == ["cam01", "cam02"]


@pytest.mark.parametrize("page", sorted(DOCS.glob("*.md")), ids=lambda p: p.name)
def test_docs_stand_on_their_own(page):
    """The docs are the project's: they cite no file outside the repository."""
    text = page.read_text(encoding="utf-8")
    assert "../shared" not in text
    assert re.search(r"\b(DESIGN|PAPER)\.md\b", text) is None
