"""What every study's command line shares, below the CLI itself (``mami_drake.cli`` imports it;
a study's ``add_parser`` and ``_cmd_*`` use it without importing the CLI, which imports them).

- :class:`CliError`: a user error, printed as one line with exit code 2;
- :func:`writable_place`: ``--out`` / ``--html`` checked before a run (a probe file written);
- :func:`add_engine_options`: ``--processes``, ``--scheduler`` and ``--resume``;
- :data:`INTERRUPTED_EXIT`: the exit code of a command stopped by Ctrl-C;
- :func:`run_study_command`: a study's own ``python -m`` entry, with the CLI's one-line errors.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["INTERRUPTED_EXIT", "CliError", "add_engine_options", "run_study_command", "writable_place"]

INTERRUPTED_EXIT = 130
"""The exit code of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it)."""


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def add_engine_options(p, *, resume: str | None) -> None:
    """--processes and --scheduler (where the study's runs go), and --resume for a journaled study."""
    p.add_argument("--processes", type=int, default=None,
                   help="local Dask worker processes (default: one per core; 1: in this process); "
                   "results do not depend on it")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on the existing Dask cluster whose scheduler is ADDRESS (e.g. tcp://host:8786) "
                   "instead of local workers (docs/cluster.md)")
    if resume:
        p.add_argument("--resume", action="store_true",
                       help=f"keep the runs that {resume} holds (from an interrupted run of the same study) "
                       "and run only the others")


class _OneLineParser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage otherwise)
        raise CliError(message)


def run_study_command(name: str, add_parser, argv: list[str]) -> int:
    """Runs the subcommand ``name`` that ``add_parser(sub)`` registers on ``argv`` (a study's
    ``python -m`` entry): its user errors as one line and exit 2, as ``mami-drake NAME`` does."""
    parser = _OneLineParser(prog=f"mami-drake {name}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_OneLineParser)
    add_parser(sub)
    try:
        args = parser.parse_args([name, *argv])
        return args.func(args)
    except (CliError, ValueError, FileNotFoundError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"mami-drake: error: {msg}", file=sys.stderr)
        return 2


def writable_place(path: str, *, what: str, directory: bool) -> Path:
    """``path`` if the command can write there, checked before the run (a run's results are
    not lost to a bad --out): a directory (or a file, ``directory=False``) that exists as the
    other kind is refused; the directory (the file's folder) is made, a probe file written in
    it, and both removed again, so a place the permission bits allow but the file system refuses (/sys,
    /proc, a read-only mount, a full disk) is refused here, in one line, not after the run."""
    import os
    import tempfile

    out = Path(path)
    if directory and out.exists() and not out.is_dir():
        raise CliError(f"{what} {path} is an existing file, not a directory")
    if not directory and out.is_dir():
        raise CliError(f"{what} {path} is an existing directory, not a file")
    place = out if directory else out.parent
    existing = place
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise CliError(f"{what} {path}: {existing} is a file, so {place} cannot be made")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise CliError(f"{what} {path}: {existing} is not writable")
    if directory and out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise CliError(f"{what} {path} is not writable")
    if not directory and out.exists() and not os.access(out, os.W_OK):
        raise CliError(f"{what} {path} is not writable")
    made = []  # the folders the probe makes, removed after it: nothing is left by a refused command
    try:
        for folder in reversed((place, *place.parents)):
            if not folder.exists():
                folder.mkdir()
                made.append(folder)
        fd, probe = tempfile.mkstemp(prefix=".mami-drake-probe-", dir=place)
        try:
            os.write(fd, b"probe")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise CliError(f"{what} {path}: cannot write in {place}: {reason}") from None
    finally:
        for folder in reversed(made):
            try:
                folder.rmdir()
            except OSError:
                break
    return out
