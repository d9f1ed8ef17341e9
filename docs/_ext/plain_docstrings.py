"""Docstrings as the project writes them, made into reStructuredText for autodoc.

The package's docstrings are plain text with Sphinx roles (``:class:``, ``:func:``), field
lists (``Args:`` blocks) and ``.. pydrake_system::`` blocks; formulas sit in indented blocks
under the sentence that introduces them, and norms are written ``|x|``. Read as
reStructuredText those are errors (an indented block is a block quote that needs blank lines
around it, ``|x|`` is a substitution). This hook rewrites each docstring before autodoc parses
it, changing no word:

- ``|`` becomes ``\\|`` (no docstring uses substitutions), a word's trailing underscore
  before a colon (a field named ``pose_:``) is escaped (it is no link), and an inline literal
  followed by ``^`` (````x``^2``) gets a space (no docstring means a power of markup);
- an indented block that follows a text line with no blank line between becomes a literal
  block (``::`` after that line and a blank line), as the formula it is;
- a blank line is put after an indented block that ends against a dedented line.
"""

import re

_MARKUP = re.compile(r"^(\.\. |:[A-Za-z_ ]+:|[-*+] |\d+\. |[A-Za-z_ ]+:$)")


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip(" "))


def rewrite(lines: list[str]) -> list[str]:
    out: list[str] = []
    in_directive = None  # indentation of a ``.. directive::`` whose body is kept as it is
    in_literal = None  # indentation of the text line that opened a literal block
    for line in lines:
        text = line.rstrip()
        ind = _indent(text) if text else None
        if in_directive is not None:
            if text and ind <= in_directive:
                in_directive = None
            else:
                out.append(text)
                continue
        if in_literal is not None:
            if text and ind <= in_literal:
                if out and out[-1].strip():
                    out.append("")
                in_literal = None
            else:
                out.append(text)
                continue
        if text.lstrip().startswith(".. "):
            if out and out[-1].strip():
                out.append("")
            in_directive = ind
            out.append(text)
            continue
        text = text.replace("|", "\\|")
        text = re.sub(r"(\w)_:", r"\1\\_:", text)
        text = text.replace("``^", "`` ^")
        prev = next((p for p in reversed(out) if p.strip()), None)
        prev_adjacent = bool(out) and bool(out[-1].strip())
        if text and prev is not None and prev_adjacent and ind > _indent(prev):
            stripped = prev.lstrip()
            if not _MARKUP.match(stripped) and not stripped.endswith("::"):
                # A formula under its sentence: a literal block.
                out[-1] = out[-1] + ("::" if not out[-1].endswith(":") else ":")
                out.append("")
                in_literal = _indent(prev)
                out.append(text)
                continue
        if text and prev is not None and prev_adjacent and ind < _indent(out[-1]) and not _MARKUP.match(text.lstrip()):
            if not _MARKUP.match(out[-1].lstrip()):
                out.append("")
        out.append(text)
    return out


def _process(app, what, name, obj, options, lines):
    lines[:] = rewrite(lines)


def setup(app):
    app.connect("autodoc-process-docstring", _process)
    return {"parallel_read_safe": True, "parallel_write_safe": True, "version": "1"}
