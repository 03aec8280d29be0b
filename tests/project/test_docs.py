"""The project's own docs hold together: every `docs/<page>.md, <Section>` the code cites, every
link (to a file, and to a heading by its GitHub anchor) and every repository path that README.md
and docs/ name, exists; the README stays a front page; the data-flow diagram and the store table
name every stage and every array the code has; docs/figures.md's figures and
docs/measurements.md's entries each name their command, and the README's headline figures are
figures.md's."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
from tests.conftest import REPO_ROOT

ROOT = REPO_ROOT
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


def anchors(page: Path) -> set[str]:
    """Every anchor GitHub gives `page`'s headings: a heading whose anchor an earlier one already
    took gets `-1`, `-2`, ... appended, so a link to the bare anchor reaches the first of them."""
    seen: dict[str, int] = {}
    found = set()
    for heading in headings(page):
        base = anchor(heading)
        count = seen.get(base, 0)
        seen[base] = count + 1
        found.add(base if count == 0 else f"{base}-{count}")
    return found


def citations(text: str) -> list[tuple[str, list[str]]]:
    """Each `docs/<page>.md, <Section>` of `text`: the page, and what the section may be: up to the
    line's end, or on to the next punctuation when a line break splits the section's name."""
    found = []
    for match in CITATION.finditer(text):
        candidates = [match[2]]
        wrapped = re.match(r"\n[ \t#]*([\w -]*?)\s*(?=[().;:,`])", text[match.end():])
        if wrapped and wrapped[1]:
            candidates.append(f"{match[2]} {wrapped[1]}")
        found.append((match[1], candidates))
    return found


def test_citation_pattern_reads_the_section():
    text = "see docs/method.md, Personalisation) and docs/formats.md,\n    Heatmap convention: the affine"
    assert CITATION.findall(text) == [("method.md", "Personalisation"), ("formats.md", "Heatmap convention")]
    assert citations("(docs/formats.md, Store\n    layout). The") == [("formats.md", ["Store", "Store layout"])]


def test_anchor_follows_github():
    assert anchor("Marginals, mean and covariance") == "marginals-mean-and-covariance"
    assert anchor("Sum-product on the tree") == "sum-product-on-the-tree"
    assert anchor("2026-12-21 19:20-20:33, BlazePose lite / full / heavy") == "2026-12-21-1920-2033-blazepose-lite--full--heavy"
    assert anchor("`harvest run`'s cost") == "harvest-runs-cost"


def test_repeated_headings_get_numbered_anchors(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("# Title\n## Notes\n```\n## not a heading\n```\n## Notes\n### Notes\n")
    assert anchors(page) == {"title", "notes", "notes-1", "notes-2"}


def test_docs_exist():
    assert {p.name for p in DOCS.glob("*.md")} >= {"architecture.md", "formats.md", "method.md"}


def test_every_cited_section_exists():
    missing = []
    for folder in CODE_DIRS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            for page, sections in citations(path.read_text(encoding="utf-8")):
                target = DOCS / page
                if not target.is_file() or not set(sections) & set(headings(target)):
                    missing.append(f"{path.relative_to(ROOT)}: docs/{page}, {sections[-1]}")
    assert missing == []


def broken_links(page: Path, root: Path = ROOT) -> list[str]:
    """The relative links of `page` that reach no file of the repository at `root`, or a markdown
    page's anchor that none of its headings has."""
    broken = []
    for target in LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", target):
            continue
        path, _, fragment = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.is_relative_to(root.resolve()) or not resolved.exists():
            broken.append(target)
        elif fragment and resolved.suffix == ".md" and fragment not in anchors(resolved):
            broken.append(target)
    return broken


def test_broken_links_are_found(tmp_path):
    repo = tmp_path / "repo"
    (repo / "docs").mkdir(parents=True)
    (repo / "docs" / "other.md").write_text("# Other\n## Part two\n")
    (tmp_path / "outside.md").write_text("# Outside\n")
    page = repo / "README.md"
    page.write_text("[a](docs/other.md#part-two) [b](docs/other.md#part-three) [c](docs/gone.md) "
                    "[d](#front) [e](#back) [f](../outside.md) [g](https://example.org/x#y)\n# Front\n")
    assert broken_links(page, root=repo) == ["docs/other.md#part-three", "docs/gone.md", "#back", "../outside.md"]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_resolves(page):
    assert broken_links(page) == []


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


def section_text(page: Path, heading: str) -> str:
    """The text of `page` under `heading`, to the next heading of the same or a higher level."""
    lines = page.read_text(encoding="utf-8").splitlines()
    level = next(line.split(" ")[0] for line in lines if line.lstrip("#").strip() == heading and line.startswith("#"))
    start = next(i for i, line in enumerate(lines) if line.startswith(level + " ") and line.lstrip("#").strip() == heading)
    end = next((i for i in range(start + 1, len(lines)) if re.match(rf"#{{1,{len(level)}}} ", lines[i])), len(lines))
    return "\n".join(lines[start + 1:end])


def code_blocks(text: str) -> list[str]:
    return re.findall(r"```[a-z]*\n(.*?)```", text, re.DOTALL)


def _callee(node: ast.expr) -> str | None:
    return node.id if isinstance(node, ast.Name) else node.attr if isinstance(node, ast.Attribute) else None


def stored_arrays() -> dict[str, set[tuple[str, int | None]]]:
    """Every array a round of the store can hold, from the code: each `"name": ArraySpec(shape,
    dtype, ...)` under harvest_tasks/ (the specs the stages' `output_specs` create), as its
    dtype's name and its rank (None where the shape unpacks a call, as the heatmap size)."""
    found: dict[str, set[tuple[str, int | None]]] = {}
    for path in sorted((ROOT / "harvest_tasks").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.Dict):
                continue
            for key, value in zip(node.keys, node.values):
                if not (isinstance(key, ast.Constant) and isinstance(key.value, str) and isinstance(value, ast.Call)
                        and _callee(value.func) == "ArraySpec"):
                    continue
                shape, dtype = value.args[0], value.args[1]
                rank = (len(shape.elts) if isinstance(shape, ast.Tuple)
                        and not any(isinstance(e, ast.Starred) for e in shape.elts) else None)
                found.setdefault(key.value, set()).add((_callee(dtype), rank))
    return found


@pytest.mark.slow
def test_stored_arrays_are_found_in_the_code():
    arrays = stored_arrays()
    assert {"heatmaps", "keypoints2d", "persons", "members", "mean", "cov", "selected"} <= set(arrays)
    assert ("float16", None) in arrays["heatmaps"] and ("bool", 3) in arrays["selected"]


# A row of the store table: `    name   (axis, axis, ...)  dtype  meaning`.
STORE_ROW = re.compile(r"^ {4}(\w+)\s+\(([^)]*)\)\s+(\w+)\b", re.MULTILINE)


def store_table() -> dict[str, tuple[str, int]]:
    """docs/formats.md's store table: each array's dtype and rank, by name."""
    block = next(b for b in code_blocks(section_text(DOCS / "formats.md", "Store layout")) if "round-<k>/" in b)
    return {name: (dtype, len(axes.split(","))) for name, axes, dtype in STORE_ROW.findall(block)}


@pytest.mark.slow
def test_store_table_has_every_array_the_code_creates():
    table, arrays = store_table(), stored_arrays()
    assert sorted(set(arrays) - set(table)) == [], "arrays the code creates that docs/formats.md does not list"
    assert sorted(set(table) - set(arrays) - {"done"}) == [], "arrays docs/formats.md lists that the code does not create"
    wrong = {name: (table[name], sorted(specs, key=str)) for name, specs in arrays.items()
             if not any(dtype == table[name][0] and rank in (None, table[name][1]) for dtype, rank in specs)}
    assert wrong == {}, "dtype or number of axes differs between docs/formats.md and the code"


def data_flow_diagram() -> str:
    return code_blocks(section_text(DOCS / "architecture.md", "Data flow"))[0]


def test_data_flow_diagram_shows_every_stage_in_order():
    from harvest_tasks.stages import STAGES

    starts = [line.split()[0] for line in data_flow_diagram().splitlines() if line.strip()]
    assert [word for word in starts if word in STAGES] == list(STAGES)


def test_data_flow_diagram_names_every_stored_array():
    diagram = data_flow_diagram()
    missing = [name for name in sorted(stored_arrays()) if not re.search(rf"\b{name}\b", diagram)]
    assert missing == []


def test_stage_table_has_a_row_per_stage():
    from harvest_tasks.stages import STAGES

    rows = re.findall(r"^\| `(\w+)` \|", section_text(DOCS / "architecture.md", "Stages"), re.MULTILINE)
    assert rows == list(STAGES)


# What a changelog says; the docs say what is true (docs/measurements.md keeps the history).
CHANGELOG = re.compile(r"\b(no longer|now takes|not yet wired|before the restructure|used to|as before)\b",
                       re.IGNORECASE)


@pytest.mark.parametrize("page", [p for p in PAGES if p.name != "measurements.md"], ids=lambda p: str(p.relative_to(ROOT)))
def test_docs_state_what_is_true_not_what_changed(page):
    assert CHANGELOG.findall(page.read_text(encoding="utf-8")) == []


def measurement_entries() -> list[tuple[str, str]]:
    """docs/measurements.md's entries: each `###` heading and its text."""
    text = (DOCS / "measurements.md").read_text(encoding="utf-8")
    return re.findall(r"^### ([^\n]+)\n(.*?)(?=^#{1,3} |\Z)", text, re.MULTILINE | re.DOTALL)


def test_every_measurement_has_its_date_machine_and_command():
    entries = measurement_entries()
    assert len(entries) >= 10
    bad = [heading for heading, body in entries
           if not re.match(r"\d{4}-\d{2}-\d{2}\b", heading)
           or not re.search(r"^\* Machine: \S", body, re.MULTILINE)
           or not re.search(r"^\* Command: \S", body, re.MULTILINE)]
    assert bad == []


def table_rows(text: str) -> list[list[str]]:
    """The cells of each body row of the markdown tables in `text` (header and rule rows left out)."""
    return [[cell.strip() for cell in line.strip().strip("|").split(" | ")]
            for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| claim")]


def test_every_figure_has_its_command_and_its_measurement():
    rows = table_rows(section_text(DOCS / "figures.md", "Figures"))
    assert len(rows) >= 10
    bad = [" | ".join(cells)[:80] for cells in rows
           if len(cells) != 4 or "`" not in cells[2] or "](measurements.md#" not in cells[3]]
    assert bad == []


README_LINES = 150
HEADLINE_FIGURES = 10
NUMBER = re.compile(r"\d+(?:\.\d+)?")
MEASUREMENT_LINK = re.compile(r"\]\((?:docs/)?measurements\.md#([^)\s]+)\)")


def test_readme_is_a_front_page():
    assert len((ROOT / "README.md").read_text(encoding="utf-8").splitlines()) <= README_LINES


def test_readme_gives_the_two_commands_first():
    """`make demo` and `make test`, alone in the README's first code block, each a Makefile target."""
    commands = [line.split("#")[0].split() for line in code_blocks((ROOT / "README.md").read_text(encoding="utf-8"))[0].splitlines()]
    assert commands == [["make", "demo"], ["make", "test"]]
    targets = set(re.findall(r"^([\w-]+):", (ROOT / "Makefile").read_text(encoding="utf-8"), re.MULTILINE))
    assert {"demo", "test"} <= targets


def test_readme_shows_a_small_picture_from_docs_images():
    pictures = re.findall(r"!\[[^\]]*\]\((docs/images/[^)\s]+)\)", (ROOT / "README.md").read_text(encoding="utf-8"))
    assert len(pictures) == 1
    assert (ROOT / pictures[0]).stat().st_size <= 300_000


def test_readme_headline_figures_are_figures_md_figures():
    """Each README figure links an entry of docs/measurements.md that a row of docs/figures.md links
    too, and every number of the figure is in those rows, so a figure replaced in figures.md cannot
    stay behind in the README."""
    figures = table_rows(section_text(DOCS / "figures.md", "Figures"))
    headline = table_rows(section_text(ROOT / "README.md", "Headline figures"))
    assert 1 <= len(headline) <= HEADLINE_FIGURES
    assert {len(cells) for cells in headline} == {3}, "each headline row: claim | figure | measured"
    stale = []
    for claim, figure, measured in headline:
        entries = MEASUREMENT_LINK.findall(measured)
        sources = [" | ".join(row) for row in figures if set(entries) & set(MEASUREMENT_LINK.findall(row[-1]))]
        known = {number for source in sources for number in NUMBER.findall(source)}
        if not entries or not sources or not set(NUMBER.findall(figure)) <= known:
            stale.append(claim[:60])
    assert stale == []
