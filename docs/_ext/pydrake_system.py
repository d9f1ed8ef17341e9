"""The ``.. pydrake_system::`` directive of Drake's docstrings, rendered as a block diagram.

A system's docstring lists its ports the way Drake's own documentation does::

    .. pydrake_system::

        name: JointServo
        input_ports:
        - reading
        - desired
        output_ports:
        - actuation

This renders it as a box with the inputs on its left and the outputs on its right (a literal
block, as Drake's site draws it). A block that is not a mapping with a ``name`` is an error.
"""

from docutils import nodes
from docutils.parsers.rst import Directive


def _parse(lines):
    """The directive's small YAML subset: ``name: X``, and ``input_ports:`` / ``output_ports:``
    followed by ``- port`` items (a port may carry a parenthesised note)."""
    out = {"name": None, "input_ports": [], "output_ports": []}
    key = None
    for raw in lines:
        line = raw.strip()
        if not line:
            continue
        if line.startswith("- "):
            if key not in ("input_ports", "output_ports"):
                raise ValueError(f"a port item outside input_ports / output_ports: {line!r}")
            out[key].append(line[2:].strip())
            continue
        name, sep, value = line.partition(":")
        if not sep or name.strip() not in out:
            raise ValueError(f"unknown pydrake_system line {line!r} (name, input_ports, output_ports)")
        key = name.strip()
        if key == "name":
            out["name"] = value.strip()
        elif value.strip() not in ("", "[]"):
            raise ValueError(f"{key} takes a list of '- port' lines, got {value.strip()!r}")
    if not out["name"]:
        raise ValueError("a pydrake_system block needs a name")
    return out


def render(system) -> str:
    """The box: inputs ``name ->`` on the left, ``-> name`` outputs on the right."""
    name, ins, outs = system["name"], system["input_ports"], system["output_ports"]
    rows = max(len(ins), len(outs), 1)
    width = max(len(name), 3) + 4
    left = max((len(p) for p in ins), default=0)
    lines = [" " * (left + 4) + "+" + "-" * width + "+",
             " " * (left + 4) + "|" + name.center(width) + "|"]
    for i in range(rows):
        a = f"{ins[i]} -->" if i < len(ins) else ""
        b = f"--> {outs[i]}" if i < len(outs) else ""
        lines.append(a.rjust(left + 4) + "|" + " " * width + "|" + (" " + b if b else ""))
    lines.append(" " * (left + 4) + "+" + "-" * width + "+")
    return "\n".join(lines)


class PydrakeSystem(Directive):
    has_content = True

    def run(self):
        try:
            system = _parse(self.content)
        except ValueError as exc:
            raise self.error(f"pydrake_system: {exc}") from None
        text = render(system)
        return [nodes.literal_block(text, text, classes=["pydrake-system"])]


def setup(app):
    app.add_directive("pydrake_system", PydrakeSystem)
    return {"parallel_read_safe": True, "parallel_write_safe": True, "version": "1"}
