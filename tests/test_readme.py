"""The README is the front door and docs/ the rooms: the commands, the snippet, the pictures,
the links and the tables work, and each page says what it should."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *DOCS]
SPLIT = [ROOT / "README.md", *(ROOT / "docs" / f"{n}.md" for n in (
    "comparison", "sampled_controller", "macro_micro_results", "mechanisms", "macro_robot", "architecture",
    "simulation", "verification", "studies", "corrections", "performance", "tradeoff", "figures"))]
"""The README and the pages its former sections moved to."""


def _block_after(marker: str) -> str:
    """The body of the first fenced code block after an HTML comment marker."""
    m = re.search(re.escape(marker) + r"\s*\n```[a-z]*\n(.*?)\n```", README, flags=re.S)
    assert m, f"README.md: no code block after {marker}"
    return m.group(1)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


@pytest.mark.parametrize("marker", ["<!-- main-command -->", "<!-- test-command -->"])
def test_quick_start_commands_are_one_line_each(marker):
    body = _block_after(marker)
    assert len(body.splitlines()) == 1
    assert body.startswith("python3.11 -m venv .venv && .venv/bin/pip install ")


def test_ci_finds_the_test_command():
    # The same extraction as .ci/run's awk: the first line inside the fence after the marker.
    lines = README.splitlines()
    i = lines.index("<!-- test-command -->")
    fence = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
    assert "pytest" in lines[fence + 1]
    assert "<!-- test-command -->" in (ROOT / ".ci" / "run").read_text()


def test_api_snippet_runs_and_prints_a_small_error():
    code = _block_after("<!-- api-snippet -->")
    assert len([line for line in code.splitlines() if line.strip()]) <= 12
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md:api-snippet", "exec"), {"__name__": "readme_snippet"})
    printed = out.getvalue().splitlines()
    assert printed[0].startswith("pose [")
    peak, bound = (float(v) for v in printed[-1].split())
    assert 0 < peak < 1e-3  # metres: the robust law tracks to a fraction of a millimetre
    assert 0 < bound < 0.1


def _section(text: str, heading: str) -> str:
    """The body of the ``## heading`` section of ``text`` (up to the next ``## ``)."""
    i = text.index(f"\n## {heading}\n")
    j = text.find("\n## ", i + 1)
    return text[i:] if j < 0 else text[i:j]


def test_the_readme_is_a_door_of_at_most_300_lines():
    assert len(README.splitlines()) <= 300


def test_quick_start_has_exactly_the_two_commands():
    blocks = re.findall(r"^```[a-z]*\n(.*?)\n```", _section(README, "Quick start"), flags=re.S | re.M)
    assert len(blocks) == 2, blocks
    assert [len(b.splitlines()) for b in blocks] == [1, 1]
    assert "mami-drake reproduce --out results" in blocks[0] and "pytest" in blocks[1]


def _parser():
    from mami_drake.cli import build_parser

    return build_parser()


def _subcommands(parser) -> dict:
    import argparse

    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return sub.choices


def test_every_command_in_the_table_parses_and_every_command_is_in_the_table():
    import shlex

    table = _section(README, "Commands")
    commands = re.findall(r"^\| `(mami-drake [^`]+)` \|", table, flags=re.M)
    assert len(commands) >= 10
    parser = _parser()
    for command in commands:
        argv = shlex.split(command)[1:]
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            pytest.fail(f"README.md's command table: {command!r} does not parse")
        assert args.command == argv[0]
    listed = {shlex.split(c)[1] for c in commands}
    assert listed == set(_subcommands(parser)), "README.md's command table and `mami-drake --help` differ"


def test_first_result_is_one_short_command_with_its_cold_and_warm_time_measured():
    body = _block_after("<!-- first-result -->")
    assert body.splitlines() == [".venv/bin/mami-drake microstage --short --out ms"]
    args = _parser().parse_args(body.split()[1:])
    assert args.short
    section = _section(README, "First results in minutes")
    def figure(kind):
        (v,) = re.findall(rf"\*\*(\d+(?:\.\d+)?) s {kind}\*\*", section)
        return float(v)

    after_main, warm, cold = figure("after the main command"), figure("warm"), figure("cold")
    # The first run after the main command (which compiles every kernel) within 3 minutes, and
    # every figure in minutes: under 5 once compiled.
    assert 0 < warm <= after_main < 180 and after_main < cold < 900
    assert len(re.findall(r"load average\s+[0-9.]+", section)) == 3  # each figure with its machine's load
    from mami_drake.studies.microstage import SHORT_DURATION, study_cases

    assert f"first {SHORT_DURATION:g} s" in section
    assert f"({len(study_cases(duration=SHORT_DURATION))} runs)" in section


def test_sap_is_expanded_at_its_first_use_and_the_glossary_defines_the_terms():
    first = README.index("SAP")
    assert "Semi-Analytic Primal" in README[first - 200:first + 200]
    glossary = _section(README, "Glossary")
    for term in ("**Macro / micro.**", "**Virtual end effector.**", "**SAP.**", "**Exact plant.**", "**The hold.**"):
        assert term in glossary, term
    assert "zero configuration" in _section(README, "The controller on a robot")
    assert "+0.3 m in x and in y" in _section(README, "The controller on a robot")


def test_release_history_lives_in_the_changelog():
    # docs pages written before this rule may still narrate theirs; the README and the pages it
    # was split into may not
    pattern = re.compile(r"(previous|last|this) release|\bmain [0-9a-f]{7}\b|\b[0-9a-f]{7}\b(?=\))")
    for page in SPLIT:
        text = page.read_text().replace('"SAP 1 ms (previous release)"', "")  # the output's own label, quoted
        found = pattern.findall(text)
        assert not found, f"{page.name} narrates release history ({found}): CHANGELOG.md holds it"
    assert "release before" in (ROOT / "CHANGELOG.md").read_text()


def _images(text: str) -> list[str]:
    return re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_picture_exists(page):
    for rel in _images(page.read_text()):
        path = page.parent / rel
        assert path.is_file(), f"{page.name} shows {rel}, which does not exist"
        assert path.stat().st_size > 5000, f"{rel} is suspiciously small"


def test_the_readme_shows_one_picture_and_the_docs_the_rest():
    assert _images(README) == ["docs/figures/diagram.png"]
    shown = {Path(rel).name for page in DOCS for rel in _images(page.read_text())}
    assert len(shown) >= 10


def test_every_picture_traces_to_a_command_on_its_page():
    import importlib.util

    spec = importlib.util.spec_from_file_location("readme_figures", ROOT / "tools" / "readme_figures.py")
    figures = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(figures)
    for page in SPLIT:
        text = page.read_text()
        images = [Path(rel).name for rel in _images(text)]
        untraced = [name for name in images if name not in figures.FIGURES]
        assert untraced == [], f"{page.name} shows {untraced}, which tools/readme_figures.py does not trace"
        for name in images:
            command = figures.OUTPUTS[figures.FIGURES[name][0]]
            assert command in text, f"{page.name}: {name}'s command {command!r} is not on the page"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_local_links_and_anchors_resolve(page):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    links = re.findall(r"\]\(([^)#\s]+)(#[^)]*)?\)", text)
    for target, anchor in links:
        if target.startswith(("http://", "https://", "mailto:")):
            continue
        path = (page.parent / target).resolve()
        assert path.exists(), f"{page.name} links to {target}, which does not exist"
        if anchor and path.suffix == ".md":
            headings = re.findall(r"^#+ (.+)$", path.read_text(), flags=re.M)
            assert anchor[1:] in {_slug(h) for h in headings}, f"{page.name}: no heading for {target}{anchor}"
    own = re.findall(r"\]\((#[^)]+)\)", text)
    slugs = {_slug(h) for h in re.findall(r"^#+ (.+)$", page.read_text(), flags=re.M)}
    for anchor in own:
        assert anchor[1:] in slugs, f"{page.name}: {anchor}"


def test_every_page_is_reachable_from_the_readme():
    linked = {Path(t).name for t in re.findall(r"\]\(docs/([^)#]+)", README)}
    assert {p.name for p in DOCS} <= linked, sorted({p.name for p in DOCS} - linked)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_tables_are_rectangular(page):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    for table in re.findall(r"((?:^\|.*\|\n)+)", text, flags=re.M):
        rows = table.strip().splitlines()
        widths = {len(re.findall(r"(?<!\\)\|", row.replace("`|`", ""))) for row in rows}
        assert len(widths) == 1, f"{page.name}: ragged table starting {rows[0][:60]!r}"


def test_the_corrections_page_lists_each_correction():
    corrections = (ROOT / "docs" / "corrections.md").read_text()
    for item in ("Eqs. 110-111", "Eq. 114", "Eq. 92", "Eq. 162", "Proposition 4", "Eqs. 96, 105",
                 "Assumption 1", "theorem1.md"):
        assert item in corrections, item
    assert "docs/corrections.md" in README


def test_the_architecture_page_names_every_package_module():
    text = (ROOT / "docs" / "architecture.md").read_text()
    package = ROOT / "mami_drake"
    for path in sorted(package.rglob("*.py")):
        if path.name == "__init__.py":
            continue
        assert path.name in text or path.stem in text, f"docs/architecture.md does not name {path.relative_to(ROOT)}"
    for folder in sorted(p for p in package.iterdir() if p.is_dir() and (p / "__init__.py").exists()):
        assert f"{folder.name}/" in text, folder.name


def test_the_prerequisites_name_graphviz_which_the_diagram_command_runs():
    """``mami-drake diagram`` runs Graphviz's ``dot`` (viz/diagram.py), so the README lists it."""
    assert 'shutil.which("dot")' in (ROOT / "mami_drake" / "viz" / "diagram.py").read_text()
    prerequisites = _section(README, "Prerequisites")
    assert "[Graphviz](https://graphviz.org)" in prerequisites and "`dot` on the `PATH`" in prerequisites


def test_gitignore_covers_a_second_venv_and_every_output_folder_the_readme_names():
    import shutil
    import subprocess

    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    pages = [README] + [p.read_text() for p in sorted((ROOT / "docs").glob("*.md"))]
    outs = {o for text in pages for o in re.findall(r"--out ([\w./-]+)(?=[\s`])", text)}
    tracked = set(subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split())
    # the placeholders, a place outside the checkout, and a committed file a command regenerates
    outs = {o for o in outs if o not in ("DIR", "X") and not o.startswith("/") and o not in tracked}
    assert {"results", "ms", "run", "mc", "tr", "iso_industrial", "ms_ind"} <= outs
    paths = [f"{o}/x" if "." not in o else o for o in sorted(outs)] + [".venv2/x", "venv/x", ".venv-test/x"]
    for path in paths:
        proc = subprocess.run(["git", "check-ignore", "-q", "--no-index", path], cwd=ROOT)
        assert proc.returncode == 0, f".gitignore does not ignore {path}"
    for kept in ("docs/figures/diagram.png", "tests/data/x.npz", "mami_drake/cli.py"):
        proc = subprocess.run(["git", "check-ignore", "-q", "--no-index", kept], cwd=ROOT)
        assert proc.returncode == 1, f".gitignore ignores {kept}"
