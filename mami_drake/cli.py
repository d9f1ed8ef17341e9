"""The ``mami-drake`` command line.

Every failure the user can cause (a bad option, a value out of range, an unreachable
trajectory, a malformed file) ends with a one-line message on stderr and exit code 2;
an unexpected internal error exits 1 with its traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main"]


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage otherwise)
        raise CliError(message)


def _cmd_report(args) -> int:
    from .dynamics import MamiModel
    from .parameters import ModelParameters
    from .report import format_report, model_report

    model = MamiModel(ModelParameters(payload_error=args.payload_error))
    report = model_report(model)
    print(format_report(report))
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "model_report.json").write_text(json.dumps(report, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mami-drake", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    rep = sub.add_parser("report", help="model facts at the home pose")
    rep.add_argument("--payload-error", type=float, default=0.0)
    rep.add_argument("--out", default=None, help="also write DIR/model_report.json")
    rep.set_defaults(func=_cmd_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .kinematics import ClosureError
    from .model import ModelError

    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (CliError, ModelError, ClosureError, ValueError, FileNotFoundError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"mami-drake: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
