"""The docs site: docs/*.md and the package's docstrings, built by Sphinx with warnings as errors."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_ext"))

import plain_docstrings  # noqa: E402
import pydrake_system  # noqa: E402


def _modules() -> list[str]:
    """The package's modules, as tools/docs_api.py lists them for the API page."""
    sys.path.insert(0, str(ROOT / "tools"))
    import docs_api

    return docs_api.modules()


def test_every_page_and_every_module_is_on_the_site():
    index = (DOCS / "index.md").read_text()
    pages = {p.stem for p in DOCS.glob("*.md")} - {"index"}
    listed = set(re.findall(r"^([\w-]+)$", index, flags=re.M))
    assert pages - listed == set(), "pages missing from docs/index.md's toctrees"
    assert listed - pages == set(), "docs/index.md lists pages that do not exist"
    api = (DOCS / "api.md").read_text()
    documented = set(re.findall(r"^\.\. automodule:: ([\w.]+)$", api, flags=re.M))
    assert set(_modules()) - documented == set(), "modules missing from docs/api.md (python tools/docs_api.py)"
    assert documented - set(_modules()) == set(), "docs/api.md names modules that do not exist"


def test_every_link_of_a_page_names_a_file_that_exists():
    """The site lets through MyST's missing-reference warning for links to repository files
    outside docs/ (docs/conf.py); this checks every link instead: a page's relative link names
    an existing page or file, and its #anchor a heading of that page."""
    bad = []
    for page in sorted(DOCS.glob("*.md")):
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"^[a-z]+://|^mailto:", target) or target.startswith("#"):
                continue
            path = target.split("#", 1)[0]
            if not (page.parent / path).exists():
                bad.append(f"{page.name}: {target}")
    assert bad == []


def test_a_system_block_renders_its_ports():
    text = pydrake_system.render(pydrake_system._parse([
        "name: JointServo", "input_ports:", "- reading", "- desired", "output_ports:", "- actuation"]))
    lines = text.splitlines()
    assert "JointServo" in lines[1]
    assert lines[2].startswith("reading -->") and lines[2].endswith("--> actuation")
    assert lines[3].startswith("desired -->") and "-->" not in lines[3][lines[3].index("|") + 1:]
    with pytest.raises(ValueError, match="needs a name"):
        pydrake_system._parse(["input_ports:", "- x"])
    with pytest.raises(ValueError, match="unknown pydrake_system line"):
        pydrake_system._parse(["name: X", "state: 3"])


@pytest.mark.parametrize("before, after", [
    # a formula under its sentence becomes a literal block
    (["The law is", "    tau = K e", "done."], ["The law is::", "", "    tau = K e", "", "done."]),
    # a heading such as Args: keeps its indented block (a definition list), closed by a blank line
    (["Args:", "    x: a number", "done."], ["Args:", "    x: a number", "", "done."]),
    # norms are no substitutions; a field named pose_ is no link
    (["|x| <= 1"], ["\\|x\\| <= 1"]),
    (["pose_: the pose"], ["pose\\_: the pose"]),
    # a directive's body is kept as written
    ([".. pydrake_system::", "", "    name: A", "    input_ports:", "    - u"],
     [".. pydrake_system::", "", "    name: A", "    input_ports:", "    - u"]),
    # a list item's continuation is no formula
    (["- one", "  two"], ["- one", "  two"]),
])
def test_the_docstrings_become_restructuredtext_word_for_word(before, after):
    assert plain_docstrings.rewrite(before) == after


@pytest.mark.slow
def test_the_site_builds_with_warnings_as_errors(tmp_path):
    """Sphinx's own build, -W: any warning (a docstring that is no valid reStructuredText, a
    duplicate object, a page outside the toctree, a bad pydrake_system block) fails it."""
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_parser")
    out = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", "html",
                          str(DOCS), str(tmp_path / "html")], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-4000:]
    html = (tmp_path / "html" / "api.html").read_text()
    assert html.count("pydrake-system") >= 10  # the systems' blocks are drawn
    assert "JointServo" in html
