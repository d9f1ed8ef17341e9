"""The ``mami-drake`` command line.

Every failure the user can cause (a bad option, a value out of range, an unreachable
trajectory, a malformed file, a violated assumption) ends with a one-line message on
stderr and exit code 2; an unexpected internal error exits 1 with its traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main", "build_parser"]


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage otherwise)
        raise CliError(f"{self.prog}: {message}")


def _offset(text: str):
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected DX,DY,DTHETA (three numbers), got {text!r}")
    try:
        return tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DX,DY,DTHETA (three numbers), got {text!r}") from None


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


_SCENARIO_OPTIONS = {
    "controller": "controller",
    "payload_error": "payload_error",
    "frequency": "frequency",
    "amplitude": "amplitude",
    "duration": "duration",
    "time_step": "time_step",
    "robust_form": "robust_form",
    "bounds": "bounds",
    "q_scale": "q_scale",
    "seed": "seed",
    "plant": "plant",
    "initial_offset": "initial_offset",
    "relative_mass_uncertainty": "relative_mass_uncertainty",
}


def _scenario_from_args(args):
    from .simulation import Scenario

    base = Scenario()
    if getattr(args, "scenario", None):
        from .scenario import load_scenario

        base = load_scenario(args.scenario)
    changes = {}
    for opt, field in _SCENARIO_OPTIONS.items():
        value = getattr(args, opt, None)
        if value is not None:
            changes[field] = value
    return base.replace(**changes)


def _cmd_simulate(args) -> int:
    from .experiments import write_run
    from .simulation import simulate

    scenario = _scenario_from_args(args)
    meshcat = None
    if args.html:
        from .animation import start_meshcat

        meshcat = start_meshcat()
    result = simulate(scenario, meshcat=meshcat)
    metrics = write_run(result, args.out)
    if args.html:
        from .animation import write_html

        write_html(meshcat, args.html)
    print(
        f"{scenario.controller}: peak position error {1e3 * metrics['peak_position_error']:.4g} mm, "
        f"peak small-joint excursion {metrics['peak_small_joint_excursion']:.4g} rad, "
        f"peak torque {metrics['peak_torque_norm']:.4g} N m; wrote {args.out}"
    )
    return 0


def _cmd_reproduce(args) -> int:
    from .experiments import reproduce

    base = _scenario_from_args(args)
    print(f"reproducing the paper's comparison into {args.out}")
    reproduce(args.out, base)
    print(f"wrote {Path(args.out) / 'metrics.md'}")
    return 0


def _add_scenario_options(p, *, with_controller: bool):
    from .controllers import CONTROLLER_NAMES

    if with_controller:
        p.add_argument("--controller", choices=CONTROLLER_NAMES, default=None)
    p.add_argument("--scenario", default=None, help="a scenario YAML file; options override it")
    p.add_argument("--payload-error", dest="payload_error", type=float, default=None,
                   help="plant plate mass = nominal * (1 + this), e.g. 0.2")
    p.add_argument("--frequency", type=float, default=None, help="f of Eqs. 117-118 [Hz]")
    p.add_argument("--amplitude", type=float, default=None, help="A of Eqs. 117-118 [m]")
    p.add_argument("--duration", type=float, default=None, help="simulated time [s]")
    p.add_argument("--time-step", dest="time_step", type=float, default=None, help="plant/control period [s]")
    p.add_argument("--robust-form", dest="robust_form", choices=("weighted", "paper"), default=None)
    p.add_argument("--bounds", choices=("oracle", "interval"), default=None)
    p.add_argument("--q-scale", dest="q_scale", type=float, default=None, help="scale s of Q (Eq. 113)")
    p.add_argument("--relative-uncertainty", dest="relative_mass_uncertainty", type=float, default=None,
                   help="r of the interval bounds, |m - m~| <= r m~")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--plant", choices=("sap", "exact"), default=None)
    p.add_argument("--initial-offset", dest="initial_offset", type=_offset, default=None,
                   metavar="DX,DY,DTHETA", help="plate pose offset at t = 0 [m, m, rad]")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mami-drake", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    rep = sub.add_parser("report", help="model facts at the home pose")
    rep.add_argument("--payload-error", type=float, default=0.0)
    rep.add_argument("--out", default=None, help="also write DIR/model_report.json")
    rep.set_defaults(func=_cmd_report)
    sim = sub.add_parser("simulate", help="one run: DIR/log.npz, DIR/metrics.json, DIR/run.png")
    _add_scenario_options(sim, with_controller=True)
    sim.add_argument("--out", required=True, help="output directory")
    sim.add_argument("--html", default=None, help="also record a Meshcat animation to this HTML file")
    sim.set_defaults(func=_cmd_simulate)
    repro = sub.add_parser("reproduce", help="the paper's comparison: Figs. 3-12 analogues and a table")
    _add_scenario_options(repro, with_controller=False)
    repro.add_argument("--out", required=True, help="output directory")
    repro.set_defaults(func=_cmd_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .controllers import AssumptionViolation, SingularJacobianError
    from .kinematics import ClosureError
    from .model import ModelError

    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except (
        CliError,
        ModelError,
        ClosureError,
        AssumptionViolation,
        SingularJacobianError,
        ValueError,
        FileNotFoundError,
    ) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"mami-drake: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
