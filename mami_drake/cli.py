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

from mami_drake.studies.command_line import INTERRUPTED_EXIT, CliError  # noqa: F401 (the CLI's names)
from mami_drake.studies.command_line import add_engine_options as _add_engine_options
from mami_drake.studies.command_line import writable_place as _writable_place

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage otherwise)
        # main prefixes "mami-drake: error: "; a subcommand's parser names its command once
        # ("mami-drake: error: simulate: argument --controller: ...").
        command = self.prog.removeprefix("mami-drake").strip()
        raise CliError(f"{command}: {message}" if command else message)


_VECTOR_OPTIONS: set[str] = set()
"""The options that take comma-separated numbers (their value may start with a minus sign)."""


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--path-direction -1,-1,0`` as ``--path-direction=-1,-1,0``: argparse takes a value
    that starts with '-' (and is not a plain negative number) for an option."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if token in _VECTOR_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-"):
            out.append(f"{token}={argv[i + 1]}")
            i += 2
            continue
        out.append(token)
        i += 1
    return out


def _vector_option(p, *names, **kwargs):
    """``p.add_argument``, noting an option whose value is comma-separated numbers (its type
    is marked ``vector``) in :data:`_VECTOR_OPTIONS`."""
    if getattr(kwargs.get("type"), "vector", False):
        _VECTOR_OPTIONS.update(n for n in names if n.startswith("--"))
    return p.add_argument(*names, **kwargs)


def _offset(text: str):
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected DX,DY,DTHETA (three numbers), got {text!r}")
    try:
        return tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DX,DY,DTHETA (three numbers), got {text!r}") from None


_offset.vector = True


def _cmd_report(args) -> int:
    from mami_drake.mechanisms.parallel.dynamics import MamiModel
    from mami_drake.mechanisms.parallel.geometry import ModelParameters
    from mami_drake.mechanisms.parallel.report import format_report, model_report

    model = MamiModel(ModelParameters(payload_error=args.payload_error))
    report = model_report(model)
    print(format_report(report))
    if args.out:
        out = _writable_place(args.out, what="--out", directory=True)
        out.mkdir(parents=True, exist_ok=True)
        (out / "model_report.json").write_text(json.dumps(report, indent=2))
    return 0


def _scenario_from_args(args, *, base=None):
    """The run's scenario: ``--scenario FILE`` (else ``base()``, else the defaults), then
    ``--scenario-text YAML`` on top of it, then ``--controller`` and the shortcut options
    (:data:`_SHORTCUTS`, each setting one nested field) on top of both, validated once."""
    import copy
    import dataclasses

    from mami_drake.scenario import Scenario, load_scenario, scenario_from_text

    if getattr(args, "scenario", None):
        s = load_scenario(args.scenario)
    else:
        s = base() if base is not None else Scenario()
    if getattr(args, "scenario_text", None) is not None:
        s = scenario_from_text(args.scenario_text, where="--scenario-text", defaults=s)
    if getattr(args, "motion", None) is not None:
        # One planned motion (docs/motions.md): the YAML of the scenario's motion field.
        s = scenario_from_text(f"motion: {args.motion}", where="--motion", defaults=s)
    s = copy.deepcopy(s)
    if getattr(args, "controller", None) is not None:
        s = s.with_law(args.controller)
    for flag, target, _ in _SHORTCUTS:
        value = getattr(args, _dest(flag), None)
        if value is None:
            continue
        *parents, leaf = target.split(".")
        owner = s
        for name in parents:
            owner = getattr(owner, name)
        if dataclasses.is_dataclass(owner) and leaf not in {f.name for f in dataclasses.fields(owner)}:
            if parents == ["motion"]:
                raise CliError(f"option {flag} does not apply to the {type(owner).__name__} motion (the paper's "
                               "motion's option; set the planned motion's fields in --motion)")
            raise CliError(f"option {flag} does not apply to the {owner.name} controller")
        setattr(owner, leaf, list(value) if isinstance(value, tuple) else value)
    return s.validate()


def _check_plant_payload(scenario) -> None:
    """Refuses, before the run, a payload error that makes the plant's payload heavier than its
    actuators can carry along the planned motion (the run would saturate, or fail mid-run when
    the law's assumptions break, e.g. Assumption 1 of Theorem 1 at t = 0.174 s for +500 % on the
    paper's mechanism): the torque the *plant* needs to follow the plan, with its true payload
    (and after a payload step), against the limits. The run's own check
    (:func:`~mami_drake.run.check_before_run`) judges the controller's model, the nominal one."""
    p = scenario.payload
    if p.error == 0.0 and p.step == 0.0:
        return
    from mami_drake.run import check_before_run
    from mami_drake.trajectories import InfeasibleMotion, check_planned_torque

    check_before_run(scenario)  # the controller's model first (workspace, conditioning): its message first

    nominal, true = scenario.models()
    limits = scenario.torque_limits(true)
    masses = [("payload.error", true.payload_mass)]
    if p.step_time is not None and p.step != 0.0:
        masses.append(("payload.step", true.payload_mass * (1.0 + p.step)))
    for field, mass in masses:
        plant = true if mass == true.payload_mass else true.with_payload_mass(mass)
        try:
            check_planned_torque(plant, scenario.trajectory, limits)
        except InfeasibleMotion as exc:
            first = str(exc).strip().splitlines()[0]
            raise CliError(f"{field} {getattr(p, field.split('.')[1]):g} makes the plant's payload {mass:.4g} kg "
                           f"(nominal {nominal.payload_mass:.4g} kg), more than its actuators move along the "
                           f"planned motion: {first}") from None


def mechanism_default_scenario(mechanism: str | None):
    """The scenario ``simulate --mechanism NAME`` starts from without ``--scenario``: the shipped
    ``models/scenarios/NAME.yaml`` where a built-in mechanism has one (the industrial one: the
    adaptive law on the exact plant, where the robust law's 1 kHz samples on SAP leave the light
    stage's +20 % payload error unrejected and pin it at its 1 mm stops), else the defaults."""
    from mami_drake.mechanisms import BUILTIN_MECHANISMS
    from mami_drake.resources import models_dir
    from mami_drake.scenario import Scenario, load_scenario

    path = models_dir() / "scenarios" / f"{mechanism}.yaml"
    if mechanism in BUILTIN_MECHANISMS and mechanism != "parallel" and path.is_file():
        return load_scenario(path)
    return Scenario()


def _cmd_simulate(args) -> int:
    from mami_drake.simulation import simulate
    from mami_drake.studies.comparison import write_run

    scenario = _scenario_from_args(args, base=lambda: mechanism_default_scenario(args.mechanism))
    _check_plant_payload(scenario)
    _writable_place(args.out, what="--out", directory=True)
    if args.html:
        _writable_place(args.html, what="--html", directory=False)
    meshcat = None
    if args.html:
        from mami_drake.viz.animation import start_meshcat

        meshcat = start_meshcat()
    result = simulate(scenario, meshcat=meshcat)
    from mami_drake.simulation import chattering_check

    result.metrics["chattering"] = chattering_check(scenario, result.log)
    metrics = write_run(result, args.out)
    if args.html:
        from mami_drake.viz.animation import write_html

        write_html(meshcat, args.html)
    print(_summary(scenario, metrics) + f"; wrote {args.out}")
    if "endpoint" in metrics:
        print(_endpoint_summary(metrics["endpoint"]))
    warning = _limits_warning(metrics, result.log)
    if warning:
        print(f"mami-drake: {warning}", file=sys.stderr)
    return 0


def _endpoint_summary(m: dict) -> str:
    """The end-point stage's line: the plate's true error (what the end-point sensor's loops are
    for) after the start's transient, and what the stage used."""
    from mami_drake.endpoint_metrics import SETTLE_TIME

    if m["peak_position_error_after_settle"] is None:
        parts = [f"plate ||e_xy|| {1e6 * m['peak_position_error']:.4g} um peak (the run ends before the "
                 f"{SETTLE_TIME:g} s the figures count from)"]
    else:
        parts = [f"plate ||e_xy|| {1e6 * m['peak_position_error_after_settle']:.4g} um peak after {SETTLE_TIME:g} s "
                 f"({1e6 * m['rms_position_error_after_settle']:.3g} um RMS)"]
    if "micro_stroke_used" in m:
        parts.append(f"micro stroke {m['micro_stroke_used']:.3g} of {m['micro_stroke_available']:.3g} rad")
    if "micro_stroke_used_m" in m:
        parts.append(f"{1e3 * m['micro_stroke_used_m']:.3g} of {1e3 * m['micro_stroke_available_m']:.3g} mm")
    if m.get("time_at_stroke_limit_s"):
        parts.append(f"at the micro stroke limit for {m['time_at_stroke_limit_s']:.3g} s")
    if m.get("time_saturated_s"):
        parts.append(f"torque saturated for {m['time_saturated_s']:.3g} s")
    if "m_hat_final" in m:
        parts.append(f"payload estimate {m['m_hat_final']:.4g} kg at the end")
    return "end-point: " + "; ".join(parts)


def _summary(scenario, metrics: dict) -> str:
    """The one-line summary of a run: its figures, then what went wrong in it (saturation,
    a payload outside the declared set, a violated Theorem 1 verdict, chattering)."""
    notes = []
    if metrics.get("time_in_saturation_s"):
        notes.append(f"torque saturated for {metrics['time_in_saturation_s']:.4g} s")
    if metrics.get("payload_within_declared_set") is False:
        notes.append(f"the true payload (error {scenario.payload.error:+g}) is outside the declared set "
                     f"(+-{scenario.control.law.relative_mass_uncertainty:g}): Theorem 1 does not apply")
    check = metrics.get("lyapunov_check")
    if check is not None and not check["holds"] and metrics.get("payload_within_declared_set") is not False:
        if check.get("compliant_gears"):  # the rigid theorem's hypotheses do not hold
            worst = check["worst_relative_violation"]
            notes.append(f"V left its bound (Eq. 94; worst relative violation {worst:.3g}): "
                         "not applicable on compliant gears (the disturbed Theorem 1 and the (b) a-priori "
                         "certificate apply)")
        elif check["assumptions_hold"]:
            notes.append(f"Theorem 1's V bound (Eq. 94) VIOLATED (worst relative violation "
                         f"{check['worst_relative_violation']:.3g})")
        else:  # saturated, or the state read from sensors: the theorem's setting does not hold
            notes.append(f"V left its bound (Eq. 94; worst relative violation {check['worst_relative_violation']:.3g}),"
                         " where Theorem 1 does not apply")
    chatter = metrics.get("chattering")
    if chatter and chatter["chattering"]:
        if "force_total_variation" not in chatter:
            notes.append(f"the torque chatters (total variation {chatter['torque_total_variation']:.4g} N m, "
                         f"{chatter['ratio']:.3g}x the planned motion's {chatter['planned_total_variation']:.4g} N m)")
        else:  # the revolute joints' torques and the prismatic joints' forces apart
            parts = []
            if "torque_total_variation" in chatter:
                parts.append(f"torque {chatter['torque_total_variation']:.4g} N m, {chatter['torque_ratio']:.3g}x "
                             f"the planned motion's {chatter['planned_total_variation']:.4g} N m")
            parts.append(f"force {chatter['force_total_variation']:.4g} N, {chatter['force_ratio']:.3g}x "
                         f"the planned motion's {chatter['planned_force_total_variation']:.4g} N")
            notes.append(f"the torque chatters (total variation: {'; '.join(parts)})")
    units = metrics.get("units", {})

    def figure(key: str, default_unit: str) -> str:
        return f"{metrics[key]:.4g} {units.get(key, default_unit)}"

    excursion = [figure(k, u) for k, u in (("peak_small_joint_excursion", "rad"), ("peak_small_joint_excursion_m", "m"))
                 if k in metrics]
    effort = [f"peak {what} {figure(k, u)}" for what, k, u in (("torque", "peak_torque_norm", "N m"),
                                                                ("force", "peak_force_norm", "N")) if k in metrics]
    head = (
        f"{scenario.control.law.name}: peak position error {1e3 * metrics['peak_position_error']:.4g} mm, "
        f"peak small-joint excursion {' and '.join(excursion)}, " + ", ".join(effort)
    )
    return head + "".join(f"; {n}" for n in notes)


def _limits_warning(metrics: dict, log: dict) -> str | None:
    """One line naming the joints that sat at a position limit (within
    :data:`~mami_drake.metrics.POSITION_LIMIT_TOLERANCE` of its range, or past it) or at their
    torque limit, and for how long of the run; None when none did."""
    import numpy as np

    t = np.asarray(log["t"])
    span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    n_macro = int(log["n_macro"]) if "n_macro" in log else None
    labels = [str(x) for x in np.asarray(log["phi_labels"])] if "phi_labels" in log else []
    group = {name: ("macro" if n_macro is not None and j < n_macro else "micro") for j, name in enumerate(labels)}

    def part(per_joint: dict, where: str) -> str | None:
        hit = sorted(((v, k) for k, v in (per_joint or {}).items() if v > 0), reverse=True)
        if not hit:
            return None
        (v0, j0), rest = hit[0], hit[1:]
        kind = group.get(j0, "")
        text = f"{kind + ' ' if kind else ''}joint {j0} at its {where} for {v0:.3g} s of {span:.3g} s"
        return text + "".join(f", {group.get(k, '') + ' ' if group.get(k) else ''}joint {k} for {v:.3g} s"
                              for v, k in rest)

    parts = [p for p in (part(metrics.get("time_at_position_limit_per_joint_s"), "position limit"),
                         part(metrics.get("time_in_saturation_per_joint_s"), "torque limit")) if p]
    return "warning: " + "; ".join(parts) if parts else None


STAGE_WARM_UP_SCENARIO = "parallel_macro_micro.yaml"
"""The shipped scenario whose first control periods compile the end-point stage's kernels."""
STAGE_WARM_UP_DURATION = 0.002
"""[s]: two control periods, twenty of the stage's samples: every kernel of a (b) run is called."""


def _warm_up_the_stage(*, announce) -> None:
    """Compiles (or loads) the kernels a macro-micro (b) run adds to the laws' (the actuated plant's
    derivative, the end-point stage's 10 kHz step, its outputs and the macro compensation) by a
    2 ms run of the shipped (b) scenario, whose result is dropped; nothing runs when numba's
    cache already holds them."""
    from mami_drake.kernels import endpoint as stage
    from mami_drake.kernels.jit import is_cached
    from mami_drake.plants import actuation_kernel
    from mami_drake.resources import models_dir
    from mami_drake.run import simulate
    from mami_drake.scenario import load_scenario
    from mami_drake.warmup import compile_progress

    kernels = (stage.stage_step, stage.stage_loop_outputs, stage.stage_actuation, stage.stage_compensation_outputs,
               actuation_kernel.actuated_plant_derivative)
    if all(is_cached(k) for k in kernels):
        return
    s = load_scenario(models_dir() / "scenarios" / STAGE_WARM_UP_SCENARIO)
    with compile_progress(announce):
        simulate(s.replace(motion={"duration": STAGE_WARM_UP_DURATION}))


def _cmd_reproduce(args) -> int:
    from mami_drake.studies.comparison import reproduce, reproduce_on_judges

    base = _scenario_from_args(args)
    _writable_place(args.out, what="--out", directory=True)
    print(f"reproducing the paper's comparison into {args.out}")
    if any(getattr(args, o, None) is not None for o in ("plant", "time_step", "control_period")):
        reproduce(args.out, base, processes=args.processes, scheduler=args.scheduler)  # on the plant named
    else:
        reproduce_on_judges(args.out, base, processes=args.processes, scheduler=args.scheduler)
    print(f"wrote {Path(args.out) / 'metrics.md'}")
    return 0


def _cmd_diagram(args) -> int:
    from mami_drake.viz.diagram import draw_diagram

    scenario = _scenario_from_args(args)
    _writable_place(args.out, what="--out", directory=False)
    path = draw_diagram(args.out, scenario, max_depth=args.max_depth)
    print(f"wrote {path}")
    return 0


CHECK_VIOLATED_EXIT = 3
"""Exit code of ``mami-drake check`` when the log was read but violates the V bound (or the
certificate's envelope)."""
CHECK_NOT_CERTIFIED_EXIT = 4
"""Exit code of ``mami-drake check`` when the certificate's hypothesis failed (the true payload
outside the admitted interval, the relay inequality on the log) or the log is inconsistent."""


def _floats(count: int | None):
    def parse(text: str):
        try:
            values = tuple(float(p) for p in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
        if count is not None and len(values) != count:
            raise argparse.ArgumentTypeError(
                f"expected {count} comma-separated numbers, got {len(values)}: {text!r}"
            )
        return values

    parse.vector = True
    return parse


def _load_log(path: Path) -> dict:
    import zipfile

    import numpy as np

    if not path.is_file():
        raise CliError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):  # np.load would guess "pickled data" for any other bytes
        raise CliError(f"{path}: not an .npz archive (expected the named arrays t, eps, eps_dot of np.savez)")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CliError(f"{path}: cannot read as .npz: {msg}") from None


def _gains_for_log(path: Path, args):
    """Gains of a logged run: the options, else the run's metrics.json beside it, else defaults."""
    from mami_drake.control.gains import FeedbackGains
    from mami_drake.simulation import Scenario

    base = Scenario().gains
    q_scale, lambdas, source = base.q_scale, tuple(base.lambdas), "defaults"
    metrics = path.parent / "metrics.json"
    if metrics.is_file() and (args.q_scale is None or args.lambdas is None):
        try:
            gains = json.loads(metrics.read_text()).get("feedback_gains", {})
            q_scale = float(gains.get("q_scale", q_scale))
            lambdas = tuple(float(v) for v in gains.get("lambdas", lambdas))
            source = str(metrics)
        except (ValueError, TypeError, AttributeError) as exc:
            raise CliError(f"{metrics}: cannot read the run's gains: {exc}") from None
    if args.q_scale is not None or args.lambdas is not None:
        both = args.q_scale is not None and args.lambdas is not None
        source = "options" if both else source + " and options"
    q_scale = args.q_scale if args.q_scale is not None else q_scale
    lambdas = args.lambdas if args.lambdas is not None else lambdas
    return FeedbackGains(tuple(lambdas), q_scale), source


def _cmd_check(args) -> int:
    from mami_drake.analysis import check_lyapunov_log

    path = Path(args.log)
    log = _load_log(path)
    gains, source = _gains_for_log(path, args)
    d = check_lyapunov_log(log, gains, rtol=args.rtol).as_dict()
    print(f"{path}: {d['n_samples']} samples, t = {d['t0']:.6g}..{d['t_end']:.6g} s; "
          f"lambda = {tuple(gains.lambdas)}, s = {gains.q_scale:g} (from {source})")
    print(f"  delta_m = {d['delta_m']:.6g}, 1/(4 delta_m) = {d['v_ultimate']:.6g}, V0 = {d['V0']:.6g}, "
          f"V_max = {d['V_max']:.6g}, V_final = {d['V_final']:.6g}")
    compliant = bool(d.get("compliant_gears"))
    if compliant:  # the rigid theorem's bound, reported as what V did, not as a verdict
        seen = _v_bound_text(d).replace("VIOLATED, ", "V left it, ").replace("holds, ", "V stayed under it, ")
        print(f"  V bound (Eq. 94):      not applicable (compliant gears); {seen}")
    else:
        print(f"  V bound (Eq. 94):      {_v_bound_text(d)}")
    print(f"  eps envelope (Cor. 1): {_bound_text(d['eps_envelope_holds'], d['eps_envelope_margin'], ' m')}; "
          f"the projected envelope: {_headroom(d['eps_projected_margin'], ' m')}")
    print(f"  dV/dt (Eq. 161):       a sufficient condition, not the verdict: met at "
          f"{d['dvdt_fraction']:.4g} of the samples, {_headroom(d['dvdt_margin'], '', 'at the worst')}")
    if d["v_log_mismatch"] is not None:
        print(f"  logged V vs V(eps):    {d['v_log_mismatch']:.3g} relative")
    if d["saturated_from"] is not None:
        print(f"  torque saturated from t = {d['saturated_from']:.6g} s: Theorem 1 does not apply from there")
    if compliant:
        print(f"  Theorem 1 V bound: {d['verdict']}")
    else:
        print(f"  Theorem 1 V bound: {'holds' if d['holds'] else 'VIOLATED'} (rtol {d['rtol']:g})")
    from mami_drake.verification.certificate import certificate_exit, certificate_for_log_file, certificate_lines

    metrics = path.parent / "metrics.json"
    cert = certificate_for_log_file(log, json.loads(metrics.read_text()) if metrics.is_file() else None)
    print("\n".join(certificate_lines(cert)))
    prior = _a_priori_comparison(log, json.loads(metrics.read_text()) if metrics.is_file() else None)
    print("\n".join(prior))
    from mami_drake.verification.endpoint_a_priori import endpoint_a_priori_for_log_file, pair_exit

    pair = endpoint_a_priori_for_log_file(log, json.loads(metrics.read_text()) if metrics.is_file() else None)
    if pair is not None:
        print("\n".join(pair))
    # The (b) tier's own verdict: 3 violated, 4 a hypothesis failed on the run (the larger wins).
    code = max(certificate_exit(cert), pair_exit(pair))
    if code == 0 and any(line.startswith("  certificate (a priori): VIOLATED") for line in prior):
        code = CHECK_VIOLATED_EXIT
    if any(line.startswith("  certificate (a priori): HYPOTHESIS FAILED") for line in prior):
        code = max(code, CHECK_NOT_CERTIFIED_EXIT)  # the a-priori envelope does not apply to this run
    if cert is not None and cert.get("status") == "log inconsistent":
        return CHECK_NOT_CERTIFIED_EXIT  # the log itself is not to be trusted, V bound included
    if not d["holds"] and not compliant:  # on compliant gears the rigid V bound is not applicable
        return CHECK_VIOLATED_EXIT
    return code


def _cmd_certify(args) -> int:
    from mami_drake.verification.a_priori import a_priori_certificate, a_priori_lines
    from mami_drake.verification.sdp import CertificateRefused

    scenario = _scenario_from_args(args)
    if scenario.endpoint.sensor.enabled and scenario.endpoint.loop.enabled:
        # The macro-micro pair (b): the plate's a-priori envelope (docs/certificate.md §11).
        from mami_drake.verification.endpoint_a_priori import endpoint_a_priori_certificate, endpoint_a_priori_lines

        print("\n".join(endpoint_a_priori_lines(endpoint_a_priori_certificate(scenario))))
        return 0
    from mami_drake.verification.certificate import settings_from_scenario

    if settings_from_scenario(scenario).law == "adaptive":
        # The adaptive law: the estimator's convergence derived from the plan (docs/certificate.md §12).
        from mami_drake.verification.adaptive_a_priori import adaptive_a_priori_certificate, adaptive_a_priori_lines

        print("\n".join(adaptive_a_priori_lines(adaptive_a_priori_certificate(scenario))))
        return 0
    try:
        ap = a_priori_certificate(scenario)
    except CertificateRefused as exc:
        raise CliError(f"no verified a-priori certificate for this scenario: {exc}") from None
    print("\n".join(a_priori_lines(ap)))
    return 0


def _a_priori_comparison(log: dict, metrics: dict | None) -> list[str]:
    """``check``'s lines comparing the run with its scenario's a-priori certificate (none when the
    scenario has none: another law, plant or loop)."""
    from mami_drake.verification.a_priori import a_priori_for_log_file, scenario_of_record
    from mami_drake.verification.certificate import settings_from_metrics

    if metrics and "scenario" in metrics and settings_from_metrics(metrics["scenario"]).law == "adaptive":
        # The adaptive law's tier: the estimator's convergence derived from the plan (docs/certificate.md §12).
        from mami_drake.verification.adaptive_a_priori import adaptive_a_priori_for_log

        try:
            scenario = scenario_of_record(metrics["scenario"])
        except (ValueError, KeyError, TypeError) as exc:
            return [f"  certificate (a priori): not computed ({str(exc).splitlines()[0]})"]
        return adaptive_a_priori_for_log(log, scenario)
    return a_priori_for_log_file(log, metrics)


def _headroom(margin: float, unit: str, where: str = "at the closest sample") -> str:
    """A bound's raw margin in words: how far below (or above) the bound the value came."""
    if margin >= 0:
        return f"{margin:.6g}{unit} below the bound {where}"
    return f"{-margin:.6g}{unit} above the bound {where}"


def _v_bound_text(d: dict) -> str:
    """The V bound's verdict in words (``d``: :func:`~mami_drake.analysis.check_lyapunov_log`'s
    dict): with a margin, the margin (absolute and relative); above the raw bound but within the
    tolerances, by how much; violated, the worst relative violation against rtol."""
    worst, rtol = d["worst_relative_violation"], d["rtol"]
    text = _bound_text(d["holds"], d["v_margin"], "", d["atol"])
    if not d["holds"]:
        return f"{text}, worst relative violation {worst:.6g} (> rtol {rtol:g})"
    if d["v_margin"] >= 0:
        return f"{text}, smallest relative margin {max(-worst, 0.0):.6g}"
    if worst <= 0:
        return f"{text}, within atol"
    return f"{text}, {worst:.6g} relative (<= rtol {rtol:g})"


def _bound_text(holds: bool, margin: float, unit: str, atol: float | None = None) -> str:
    """'holds' or 'VIOLATED' with the headroom; a value above the raw bound by no more than
    the check's tolerances (floating-point atol, the user's rtol) holds "within tolerance"."""
    if not holds:
        return f"VIOLATED, {_headroom(margin, unit)}"
    if margin >= 0:
        return f"holds, {_headroom(margin, unit)}"
    tol = f" (atol {atol:.3g})" if atol is not None else ""
    return f"holds within tolerance{tol}: {-margin:.6g}{unit} above the raw bound at the closest sample"


def _cmd_faults(args) -> int:
    from mami_drake.studies.faults import run_faults, write_faults

    base = _scenario_from_args(args)
    _writable_place(args.out, what="--out", directory=True)
    if not args.plant:
        base = base.replace(plant={"kind": "exact"})
    results = run_faults(base=base, processes=args.processes, scheduler=args.scheduler, progress=True,
                         journal=Path(args.out) / "faults.jsonl", resume=args.resume)
    paths = write_faults(results, args.out)
    refused = sum(1 for d in results if not d["survived"])
    print(f"fault catalogue: {len(results)} runs, {refused} refused; wrote {paths[-1]}")
    return 0


def _cmd_montecarlo(args) -> int:
    from mami_drake.studies.montecarlo import run_montecarlo, write_montecarlo

    base = _scenario_from_args(args)
    _writable_place(args.out, what="--out", directory=True)
    result = run_montecarlo(
        base,
        runs=args.runs,
        seed=args.seed if args.seed is not None else 0,
        processes=args.processes,
        scheduler=args.scheduler,
        payload_range=args.payload_range,
        max_offset=args.max_offset,
        progress=True,
        journal=Path(args.out) / "montecarlo.jsonl",
        resume=args.resume,
    )
    write_montecarlo(result, args.out)
    print(
        f"{result.n_runs} runs (seed {result.seed}): {result.fraction_inside:.1%} inside the envelope, "
        f"worst eps-envelope margin {result.worst_envelope_margin:.4g} m, worst V margin "
        f"{result.worst_relative_margin:.4g} (relative); wrote {args.out}"
    )
    return 0


def _cmd_tradeoff(args) -> int:
    from mami_drake.studies.tradeoff import run_tradeoff, write_tradeoff

    base = _scenario_from_args(args)
    _writable_place(args.out, what="--out", directory=True)
    rows = run_tradeoff(
        base,
        scales=args.scales,
        time_steps=args.time_steps,
        payload_errors=args.payload_errors,
        processes=args.processes,
        scheduler=args.scheduler,
        progress=True,
        journal=Path(args.out) / "tradeoff.jsonl",
        resume=args.resume,
    )
    paths = write_tradeoff(rows, args.out, base=base)
    print(f"{len(rows)} runs; wrote {', '.join(str(p) for p in paths)}")
    return 0


def _add_verification_commands(sub) -> None:
    """The Theorem 1 verification commands: check, montecarlo, tradeoff."""
    chk = sub.add_parser(
        "check",
        help="check a logged run (log.npz) against Theorem 1 / Corollary 1 and print the margins",
        description="Exit 0 if the V bound (Eq. 94) and the a-posteriori certificate hold (or are not applicable: "
        "compliant gears, another law), 3 if either is violated, 4 if a hypothesis of the certificate failed or "
        "the log is inconsistent, 2 on a bad file or option. "
        "Gains: --q-scale/--lambdas, else the metrics.json beside the log, else the defaults.",
    )
    chk.add_argument("log", help="a log.npz with t, eps, eps_dot (and optionally V)")
    chk.add_argument("--q-scale", dest="q_scale", type=float, default=None, help="scale s of Q (Eq. 113)")
    _vector_option(chk, "--lambdas", type=_floats(6), default=None, metavar="L1,...,L6",
                     help="the six lambdas of Eqs. 115-116")
    chk.add_argument("--rtol", type=float, default=0.0, help="relative tolerance of the V bound (default 0)")
    chk.set_defaults(func=_cmd_check)

    mc = sub.add_parser(
        "montecarlo",
        help="Monte Carlo over payload error and initial offset: fraction inside the envelope",
    )
    _add_scenario_options(mc, with_controller=True)
    mc.add_argument("--runs", type=int, required=True, help="number of runs")
    _add_engine_options(mc, resume="DIR/montecarlo.jsonl")
    mc.add_argument("--payload-range", dest="payload_range", type=float, default=0.2,
                    help="payload error drawn uniformly in [-R, R] (default 0.2)")
    _vector_option(mc, "--max-offset", dest="max_offset", type=_floats(3), default=(0.005, 0.005, 0.01),
                    metavar="DX,DY,DTHETA", help="initial offsets drawn uniformly in [-max, max] per axis")
    mc.add_argument("--out", required=True, help="output directory")
    mc.set_defaults(func=_cmd_montecarlo)

    fl = sub.add_parser("faults", help="the fault catalogue: fault x controller on the exact plant (DIR/faults.md)")
    _add_scenario_options(fl, with_controller=False)
    _add_engine_options(fl, resume="DIR/faults.jsonl")
    fl.add_argument("--out", required=True, help="output directory")
    fl.set_defaults(func=_cmd_faults)

    ce = sub.add_parser(
        "certify",
        help="the a-priori certificate of a scenario, from the scenario alone (no simulation)",
        description="Prints the a-priori certificate (docs/certificate.md §10; a macro-micro pair (b): §11) of the "
        "scenario's run without simulating it: the plan, the declared payload set, the gains and the hold (for (b): "
        "the micro loop, the sensor's specification and the actuation file). Exit 0 when it is computed, "
        "2 on a bad scenario or one it does not cover (the robust weighted law, exact plant, sampled, "
        "uncompensated).",
    )
    _add_scenario_options(ce, with_controller=True)
    ce.set_defaults(func=_cmd_certify)

    tr = sub.add_parser("tradeoff", help="the scale s of Q against bound, error, torque and chattering")
    _add_scenario_options(tr, with_controller=False)
    _vector_option(tr, "--scales", type=_floats(None), default=None, help="values of s (comma-separated)")
    _vector_option(tr, "--time-steps", dest="time_steps", type=_floats(None), default=None,
                    help="control periods [s] (comma-separated; default 1e-3,1e-4)")
    _vector_option(tr, "--payload-errors", dest="payload_errors", type=_floats(None), default=None,
                    help="payload errors (comma-separated; default 0.2,-0.2)")
    _add_engine_options(tr, resume="DIR/tradeoff.jsonl")
    tr.add_argument("--out", required=True, help="output directory")
    tr.set_defaults(func=_cmd_tradeoff)


def _shortcuts():
    """The shortcut options users type most: (flag, target, argparse keywords). The target is the
    dotted path of a scenario field (``motion.duration``, ``control.law.q_scale``: a setting of the
    run's law, ``sensors.noise``, ``simulator.accuracy``); every other field is set with
    ``--scenario FILE`` or ``--scenario-text YAML`` (docs/scenario.md)."""
    from mami_drake.control.sensors import VELOCITY_ESTIMATES
    from mami_drake.scenario import CONTROLLER_BACKENDS, PLANTS

    return (
        ("--mechanism", "mechanism",
         dict(help="parallel (default), parallel-drake, serial, industrial, or a mechanism description *.yaml")),
        ("--actuation", "plant.actuation",
         dict(help="each joint's motor, gear and drive: 'ideal' or a file with an actuation: section "
                   "(e.g. models/macro_strain_wave_32.actuation.yaml; docs/macro_actuation.md)")),
        ("--payload-error", "payload.error",
         dict(type=float, help="plant plate mass = nominal * (1 + this), e.g. 0.2")),
        ("--frequency", "motion.frequency", dict(type=float, help="f of Eqs. 117-118 [Hz]")),
        ("--amplitude", "motion.amplitude", dict(type=float, help="A of Eqs. 117-118 [m]")),
        ("--path-direction", "motion.path_direction",
         dict(type=_floats(3), metavar="DX,DY,DTHETA",
              help="direction d of the planned motion u_0 + A d (1 - cos 2 pi f t) (default 1,1,0: Eqs. 117-119)")),
        ("--duration", "motion.duration", dict(type=float, help="simulated time [s]")),
        ("--time-step", "plant.time_step", dict(type=float, help="SAP plant step [s]")),
        ("--control-period", "control.period",
         dict(type=float, help="controller sample period [s] (a whole number of SAP steps; default 1e-3)")),
        ("--robust-form", "control.law.form",
         dict(choices=("weighted", "paper"), help="robust controller: the weighted form or the paper's")),
        ("--bounds", "control.law.bounds", dict(choices=("oracle", "interval"))),
        ("--q-scale", "control.law.q_scale", dict(type=float, help="scale s of Q (Eq. 113)")),
        ("--relative-uncertainty", "control.law.relative_mass_uncertainty",
         dict(type=float, help="r of the interval bounds, |m - m~| <= r m~")),
        ("--hold-compensation", "control.hold_compensation",
         dict(action="store_true", help="evaluate the law at the middle of each hold (docs/hold_compensation.md)")),
        ("--seed", "seed", dict(type=int)),
        ("--plant", "plant.kind", dict(choices=PLANTS)),
        ("--controller-sampling", "control.sampling",
         dict(choices=("sampled", "continuous"),
              help="exact plant: zero-order hold at --control-period, or continuous")),
        ("--encoder-counts", "sensors.counts_per_revolution",
         dict(type=int, help="encoder counts per revolution of every actuated joint (e.g. 1048576)")),
        ("--encoder-noise", "sensors.noise",
         dict(type=float, help="standard deviation of the encoders' angle noise [rad] (seeded by --seed)")),
        ("--velocity-estimate", "sensors.velocity",
         dict(choices=VELOCITY_ESTIMATES, help="the controller's velocity: the plant's, from the measured angles, "
              "or the model-based observer (which also estimates the payload)")),
        ("--payload-step-time", "payload.step_time",
         dict(type=float, help="when the plant's payload changes in one step [s] (a payload picked up or dropped)")),
        ("--payload-step", "payload.step",
         dict(type=float, help="that step's relative size: the payload becomes (1 + this) times what it was")),
        ("--torque-limit-macro", "limits.torque_macro",
         dict(type=float, help="each macro actuator's torque limit [N m] (default: the mechanism's; inf: none)")),
        ("--torque-limit-micro", "limits.torque_micro",
         dict(type=float, help="each micro actuator's torque limit [N m] (default: the mechanism's; inf: none)")),
        ("--controller-backend", "control.backend",
         dict(choices=CONTROLLER_BACKENDS, help="the compiled kernel (default), the Python law in the same wiring, "
              "or the reference wiring, kept as a test oracle (docs/compiled_kernels.md)")),
        ("--integrator-accuracy", "simulator.accuracy",
         dict(type=float, help="exact plant: target accuracy of Drake's error-controlled integrator")),
        ("--initial-offset", "motion.initial_offset",
         dict(type=_offset, metavar="DX,DY,DTHETA", help="plate pose offset at t = 0 [m, m, rad]")),
    )


_SHORTCUTS = ()
"""The shortcut options (:func:`_shortcuts`), one row each: the one table of them."""


def _dest(flag: str) -> str:
    return flag[2:].replace("-", "_")


def _add_scenario_options(p, *, with_controller: bool):
    """--scenario FILE, --scenario-text YAML and the shortcuts (:data:`_SHORTCUTS`)."""
    from mami_drake.control.laws import LAWS

    if with_controller:
        p.add_argument("--controller", choices=tuple(LAWS), default=None)
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="a scenario YAML file (docs/scenario.md); --scenario-text and the options override it")
    p.add_argument("--scenario-text", dest="scenario_text", default=None, metavar="YAML",
                   help="scenario fields as YAML, on top of --scenario, e.g. "
                   "'{simulator: {integration_scheme: runge_kutta5}, sensors: {velocity: filtered}}'")
    p.add_argument("--motion", default=None, metavar="YAML",
                   help="the planned motion, the YAML of the scenario's motion field (docs/motions.md), e.g. "
                   "'!Circle {radius: 0.05, feed: 0.1}' or '!PointToPoint {poses: [[0,0,0],[0.01,0,0]]}'")
    for flag, _, kwargs in _SHORTCUTS:
        _vector_option(p, flag, dest=_dest(flag), default=None, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    global _SHORTCUTS
    if not _SHORTCUTS:
        _SHORTCUTS = _shortcuts()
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
    repro = sub.add_parser(
        "reproduce",
        help="the paper's comparison on the exact plant, SAP at 0.1 ms and SAP at 1 ms (or on the plant "
        "--plant/--time-step/--control-period name): Figs. 3-12 analogues and tables",
    )
    _add_scenario_options(repro, with_controller=False)
    repro.add_argument("--out", required=True, help="output directory")
    _add_engine_options(repro, resume=None)
    repro.set_defaults(func=_cmd_reproduce)
    diag = sub.add_parser("diagram", help="draw the simulation diagram (Graphviz dot) to FILE")
    _add_scenario_options(diag, with_controller=True)
    diag.add_argument("--out", required=True, help="FILE.svg, FILE.png, FILE.pdf or FILE.dot")
    diag.add_argument(
        "--max-depth",
        dest="max_depth",
        type=int,
        default=1,
        help="expand subdiagrams to this depth (1: the plant is one box)",
    )
    diag.set_defaults(func=_cmd_diagram)
    _add_verification_commands(sub)
    _add_microstage_parser(sub)  # mami-drake microstage (studies/microstage.py)
    _add_robustness_parser(sub)  # mami-drake robustness (studies/robustness.py)
    from mami_drake.studies.certificate import add_parser as _add_certificate

    _add_certificate(sub)  # mami-drake certificate (studies/certificate.py)
    from mami_drake.studies.iso9283 import add_parser as _add_iso9283
    from mami_drake.studies.macro import add_parser as _add_macro

    _add_macro(sub)  # mami-drake macro (studies/macro.py)
    _add_lcm_parsers(sub)  # mami-drake robot / control (mami_drake/robot/, docs/robot.md)
    _add_iso9283(sub)  # mami-drake iso9283 (studies/iso9283.py)
    return parser


def _add_lcm_parsers(sub) -> None:
    """``mami-drake robot`` and ``mami-drake control``: the two processes over LCM (docs/robot.md)."""
    from mami_drake.robot.settings import DEFAULT_URL, WatchdogSettings

    w = WatchdogSettings()
    for name, helptext, out, limit, limit_help in (
        ("robot", "the scenario's plant, sensors and 10 kHz end-point stage in real time over LCM (docs/robot.md)",
         "results/robot", "command_timeout", "hold when the command applied is older than this [s]"),
        ("control", "the scenario's 1 kHz controller over LCM, against mami-drake robot or a lab's robot "
         "(docs/robot.md)", "results/control", "status_timeout", "hold when no status came for this long [s]"),
    ):
        p = sub.add_parser(name, help=helptext)
        _add_scenario_options(p, with_controller=True)
        p.add_argument("--lcm-url", dest="lcm_url", default=None,
                       help=f"the LCM URL (default {DEFAULT_URL}: this host only; docs/robot.md)")
        p.add_argument("--lcm-config", dest="lcm_config", default=None, metavar="FILE",
                       help="a YAML file of settings (link:, watchdog:, hold:; docs/robot.md); the options override it")
        p.add_argument("--out", default=out, help=f"output directory (default {out})")
        flag = "--" + limit.replace("_", "-")
        p.add_argument(flag, dest=limit, type=float, default=None,
                       help=f"{limit_help} (default {getattr(w, limit):g})")
        p.add_argument("--wire-delay", dest="wire_delay", type=float, default=0.0,
                       help="test: hold every message received for this long [s]")
        p.add_argument("--wire-drop", dest="wire_drop", type=float, default=0.0,
                       help="test: lose this fraction of the messages received")
        p.set_defaults(func=_cmd_robot if name == "robot" else _cmd_control)


def _lcm_settings(args):
    """(link, watchdog, hold, faults): ``--lcm-config``'s groups (else the defaults), the options on top."""
    import dataclasses

    from mami_drake.robot.settings import CONFIG_GROUPS, WireFaults, load_lcm_config

    groups = {name: cls() for name, cls in CONFIG_GROUPS.items()}
    if args.lcm_config is not None:
        groups = load_lcm_config(args.lcm_config)
    link, watchdog = groups["link"], groups["watchdog"]
    if args.lcm_url is not None:
        link = dataclasses.replace(link, url=args.lcm_url)
    limits = {k: getattr(args, k) for k in ("command_timeout", "status_timeout") if getattr(args, k, None) is not None}
    watchdog = dataclasses.replace(watchdog, **limits)
    return link, watchdog, groups["hold"], WireFaults(delay=args.wire_delay, drop=args.wire_drop)


def _stop_on_sigterm() -> None:
    """SIGTERM stops the command as Ctrl-C does (its log written, one line)."""
    import signal
    import threading

    def stop(signum, frame):
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, stop)


def _cmd_robot(args) -> int:
    from mami_drake.robot.robot_side import run_robot

    scenario = _scenario_from_args(args)
    link, watchdog, hold, faults = _lcm_settings(args)
    _writable_place(args.out, what="--out", directory=True)
    args.interrupt_message = f"robot stopped (interrupted); log kept in {Path(args.out) / 'robot.npz'}"
    _stop_on_sigterm()
    try:
        r = run_robot(scenario, link=link, watchdog=watchdog, hold=hold, faults=faults, out=Path(args.out),
                      say=lambda line: print(line, flush=True))
    except TimeoutError as exc:
        raise CliError(f"robot: {exc}; log kept in {Path(args.out) / 'robot.npz'}") from None
    except KeyboardInterrupt:
        if not (Path(args.out) / "robot.npz").exists():
            args.interrupt_message = "robot stopped (interrupted) before it ran: no log"
        raise
    held = f"; held since {r['hold_reason']}" if r["holding"] else ""
    print(f"robot: {r['steps']} periods of {r['period'] * 1e3:g} ms to t = {r['t_end']:.3f} s, "
          f"{r['late_commands']} late commands, {r['overruns']} overruns{held}; wrote {args.out}", flush=True)
    return 3 if r["holding"] else 0


def _cmd_control(args) -> int:
    from mami_drake.robot.control_side import run_control

    scenario = _scenario_from_args(args)
    link, watchdog, _, faults = _lcm_settings(args)
    _writable_place(args.out, what="--out", directory=True)
    args.interrupt_message = f"control stopped (interrupted); log kept in {Path(args.out) / 'log.npz'}"
    _stop_on_sigterm()
    try:
        r = run_control(scenario, link=link, watchdog=watchdog, faults=faults, out=Path(args.out),
                        say=lambda line: print(line, flush=True))
    except TimeoutError as exc:
        raise CliError(f"control: {exc}; log kept in {Path(args.out) / 'log.npz'}") from None
    except KeyboardInterrupt:
        if not (Path(args.out) / "log.npz").exists():
            args.interrupt_message = "control stopped (interrupted) before it ran: no log"
        raise
    m = r.get("metrics") or {}
    err = m.get("peak_position_error")
    figure = "" if err is None else f", peak position error {err * 1e3:.4g} mm"
    print(f"control: {r['samples']} samples to t = {r['t_end'] or 0:.3f} s{figure}, {r['missed_deadlines']} missed "
          f"deadlines, {r['skipped']} incomplete samples, {r['endpoint_dropouts']} end-point dropouts"
          f"{'; held: ' + r['trip_reason'] if r['tripped'] else ''}; wrote {args.out}", flush=True)
    return 3 if r["tripped"] else 0



def _add_microstage_parser(sub) -> None:
    """``mami-drake microstage`` (mami_drake/studies/microstage.py)."""
    from mami_drake.studies.microstage import SHORT_DURATION

    p = sub.add_parser(
        "microstage",
        help="what the micro stage buys: macro alone vs macro-micro on the compliant macro "
        "(DIR/microstage.md, figures)",
    )
    p.add_argument("--out", required=True, help="output directory")
    _add_scenario_options(p, with_controller=False)
    p.add_argument("--short", action="store_true",
                   help=f"a {SHORT_DURATION:g} s run of every case (tests, notebook; --duration overrides it)")
    p.add_argument("--payload-errors", dest="payload_errors", default="0.2,-0.2",
                   help="payload errors (comma-separated; default 0.2,-0.2)")
    p.add_argument("--faults", action="store_true",
                   help="the macro-micro controller's fault rows instead (stiffness +-30 %%, friction x2, "
                   "50 ms sensor dropout, stroke limit), at the first payload error")
    p.add_argument("--macro-sweep", dest="macro_sweep", default=None, metavar="HZ,HZ,...",
                   help="the macro-alone end-point loop's bandwidth sweep instead (e.g. 2,5,10,14,20,30), at the "
                   "first payload error (DIR/macro_alone_bandwidth_sweep.png)")
    p.add_argument("--sap", action="store_true",
                   help="add (d): the macro-micro pair on the SAP plant at 0.1 ms beside the exact plant's")
    p.add_argument("--centering-bandwidth", dest="centering_bandwidth", type=float, default=None,
                   metavar="HZ", help="(b)'s centring macro loop's bandwidth (default: the scenario's)")
    p.add_argument("--cases", default=None, metavar="NAME,NAME,...",
                   help="run only these of the study's cases (e.g. macro_micro+20%%,macro_alone+20%%)")
    _add_engine_options(p, resume="DIR/microstage.journal")
    p.set_defaults(func=_cmd_microstage)


def _add_robustness_parser(sub) -> None:
    """``mami-drake robustness`` (mami_drake/studies/robustness.py)."""
    from mami_drake.studies.robustness import MOTIONS, VARIANTS

    p = sub.add_parser("robustness", help="(b) on plants it was not tuned to: transmission error, stiffness, "
                       "friction, sensor noise, two motions (DIR/robustness.md)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--scenario", default=None, metavar="FILE",
                   help="the (b) scenario (default: the shipped models/scenarios/<mechanism>_macro_micro.yaml)")
    p.add_argument("--mechanisms", default="parallel,industrial",
                   help="the mechanisms whose shipped (b) runs, without --scenario (default parallel,industrial)")
    p.add_argument("--motions", default=",".join(MOTIONS), help=f"of {', '.join(MOTIONS)}")
    p.add_argument("--payload-errors", dest="payload_errors", default="0.2", help="comma-separated (default 0.2)")
    known = f"of {', '.join(VARIANTS)}, te1_90, te2_90".replace("%", "%%")  # argparse %-formats help
    p.add_argument("--variants", default=",".join(VARIANTS), help=known)
    p.add_argument("--duration", type=float, default=2.0, help="simulated time [s] (default 2)")
    p.add_argument("--short", action="store_true",
                   help="the paper's mechanism and motion at +20 %% for 0.5 s (a SHORT run; not the table's figures)")
    _add_engine_options(p, resume="DIR/robustness.journal")
    p.set_defaults(func=_cmd_robustness)


def _cmd_robustness(args) -> int:
    import math

    from mami_drake.scenario import load_scenario
    from mami_drake.studies.microstage import SETTLE_TIME, macro_micro_scenario
    from mami_drake.studies.robustness import format_table, run_variants

    try:
        errors = tuple(float(v) for v in args.payload_errors.split(","))
    except ValueError:
        raise ValueError(f"--payload-errors must be comma-separated numbers, got {args.payload_errors!r}") from None
    duration = 0.5 if args.short else args.duration
    if not (math.isfinite(duration) and duration > SETTLE_TIME):
        raise ValueError(f"--duration must be longer than the {SETTLE_TIME:g} s the targets start at, got {duration:g}")
    if args.scenario:
        s = load_scenario(args.scenario)
        bases = {s.mechanism if "/" not in s.mechanism else Path(s.mechanism).stem: s}
    else:
        names = ("parallel",) if args.short else tuple(m for m in args.mechanisms.split(",") if m)
        bases = {m: macro_micro_scenario(m) for m in names}
    motions = ("paper",) if args.short else tuple(m for m in args.motions.split(",") if m)
    errors = (0.2,) if args.short else errors
    _writable_place(args.out, what="--out", directory=True)
    rows = run_variants(args.out, bases=bases, motions=motions, payload_errors=errors, duration=duration,
                        variants=tuple(v for v in args.variants.split(",") if v), processes=args.processes,
                        scheduler=args.scheduler, resume=args.resume, progress=True)
    missed = sum(1 for r in rows.values() if r.get("refused") or r["peak_position_error_after_settle"] > 2e-6)
    short = ", SHORT runs" if duration < 2.0 else ""
    print(format_table(rows), end="")
    print(f"robustness: {len(rows)} runs ({duration:g} s{short}), {missed} over 2 um or refused; "
          f"wrote {Path(args.out) / 'robustness.md'}")
    return 0


def _cmd_microstage(args) -> int:
    import math

    from mami_drake.control.micro_loop import EndpointLoopSettings
    from mami_drake.studies.microstage import (
        DEFAULT_DURATION,
        SETTLE_TIME,
        SHORT_DURATION,
        fault_cases,
        macro_micro_scenario,
        macro_sweep_cases,
        run_study,
        sap_cases,
        study_cases,
    )

    try:
        errors = tuple(float(v) for v in args.payload_errors.split(","))
    except ValueError:
        raise ValueError(f"--payload-errors must be comma-separated numbers, got {args.payload_errors!r}") from None
    if args.payload_error is not None:
        raise ValueError("microstage runs each of --payload-errors (default 0.2,-0.2); --payload-error is simulate's")
    if args.duration is None and args.short:
        args.duration = SHORT_DURATION
    # (b) as the scenario says: --scenario, else the shipped one of --mechanism; the options on top.
    base = _scenario_from_args(args, base=lambda: macro_micro_scenario(args.mechanism or "parallel"))
    if not base.endpoint.sensor.enabled or not base.endpoint.loop.enabled:
        raise ValueError("microstage needs a macro-micro scenario (endpoint.sensor and endpoint.loop enabled; e.g. "
                         "models/scenarios/parallel_macro_micro.yaml)")
    duration = base.duration
    if not (math.isfinite(duration) and duration > SETTLE_TIME):
        raise ValueError(f"--duration must be longer than the {SETTLE_TIME:g} s the targets start at, got {duration:g}")
    centering = args.centering_bandwidth
    if centering is not None and not (math.isfinite(centering) and centering > 0):
        raise ValueError(f"--centering-bandwidth must be a positive number of Hz, got {centering:g}")
    if args.faults and args.macro_sweep is not None:
        raise ValueError("--faults and --macro-sweep are two different studies: give one")
    common = dict(duration=duration, scenario=base)
    if args.faults:
        cases = fault_cases(payload_error=errors[0], centering_bandwidth=centering, **common)
    elif args.macro_sweep is not None:
        try:
            bandwidths = tuple(float(v) for v in args.macro_sweep.split(","))
        except ValueError:
            raise ValueError(f"--macro-sweep must be comma-separated bandwidths, got {args.macro_sweep!r}") from None
        for b in bandwidths:
            if b != 0:  # 0: the law and the feed-forward alone
                EndpointLoopSettings(joints="macro", bandwidth=b)  # refuses a bandwidth the 10 kHz loop cannot place
        cases = macro_sweep_cases(payload_error=errors[0], bandwidths=bandwidths, **common)
    else:
        cases = study_cases(payload_errors=errors, centering_bandwidth=centering, **common)
        if args.sap:
            cases += sap_cases(payload_errors=errors, centering_bandwidth=centering, **common)
    if args.cases is not None:
        wanted = [c for c in args.cases.split(",") if c]
        known = {c.name: c for c in cases}
        unknown = [c for c in wanted if c not in known]
        if unknown:
            raise ValueError(f"--cases: unknown case(s) {', '.join(unknown)}; the study's are {', '.join(known)}")
        cases = [known[c] for c in wanted]
    m = base.motion
    short = " (a SHORT run: the paper's motion lasts 2 s)" if duration < DEFAULT_DURATION else ""
    plants = "/".join(dict.fromkeys(c.scenario.plant.kind for c in cases))
    motion = (f"motion A = {m.amplitude:g} m, f = {m.frequency:g} Hz along {tuple(m.path_direction)}"
              if hasattr(m, "amplitude") else f"motion {base.trajectory.describe()}")
    print(f"microstage: {len(cases)} cases of {base.mechanism} on the {plants} plant, {duration:g} s{short}, "
          f"{motion}", flush=True)
    from mami_drake.warmup import warm_up

    _writable_place(args.out, what="--out", directory=True)
    # Only the laws the cases run (a cold cache compiles each law's period: a minute or two apiece).
    warm_up(announce=sys.stderr, laws=sorted({c.scenario.control.law.name for c in cases}))
    _warm_plant_kernels(cases)
    summary = run_study(args.out, cases=cases, progress=True, processes=args.processes,
                        scheduler=args.scheduler, resume=args.resume)
    refused = sum(1 for row in summary.values() if row["refused"])
    print(f"microstage: {len(summary)} runs of {base.mechanism} ({duration:g} s{', short' if short else ''}), "
          f"{refused} refused; wrote {Path(args.out) / 'microstage.md'}")
    return 0


def _warm_plant_kernels(cases) -> None:
    """On a cold cache, one 2 ms run of the last exact-plant case here: it compiles the plant's
    kernels (the actuated plant's derivative, which :func:`~mami_drake.warmup.warm_up` does not
    build) once, in this process and with its progress lines, instead of in every worker at
    once, silently. A refused run here is left to the study's own run of that case to report."""
    from mami_drake.kernels.jit import is_cached
    from mami_drake.plants.actuation_kernel import actuated_plant_derivative

    exact = [c for c in cases if c.scenario.plant.kind == "exact"]
    if not exact or is_cached(actuated_plant_derivative) is not False:
        return
    from mami_drake.simulation import simulate
    from mami_drake.studies.runner import RUN_ERRORS

    case = exact[-1]
    print(f"compiling the plant's kernels: a 2 ms run of {case.name} in this process, so that the study's "
          "workers load them", file=sys.stderr, flush=True)
    try:
        simulate(case.scenario.replace(motion={"duration": 2e-3}))
    except RUN_ERRORS:  # a refused run: the study runs the case itself and reports it
        pass


class _InterruptFlag:
    """Ctrl-C while a command runs: SIGINT's handler notes it (``pending``) and raises
    KeyboardInterrupt as Python's own does. The note is what tells an interrupt apart when the
    KeyboardInterrupt does not come out as itself: raised inside a compiled (numba) call it
    surfaces as ``SystemError: CPUDispatcher(...) returned a result with an exception set``
    (the KeyboardInterrupt in its chain, or not), and a library may wrap it in another error.
    Once the command is done (``quiet``) a Ctrl-C does nothing: the one-line message is being
    written, or the process is exiting.

    Installed only over Python's default handler, in the main thread: a SIGINT the process was
    started with ignored (a job in the background of a non-interactive shell) stays ignored."""

    def __init__(self):
        self.pending = False
        self.quiet = False
        self.previous = None

    def handler(self, signum, frame):
        if self.quiet:
            return
        self.pending = True
        raise KeyboardInterrupt

    def install(self) -> None:
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread():
            return
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self.previous = signal.signal(signal.SIGINT, self.handler)

    def restore(self, *, ignore: bool) -> None:
        """Puts the previous handler back; ``ignore``: SIGINT ignored instead, for the rest of a
        program whose command has finished (its exit: no traceback from the interpreter's
        shutdown)."""
        import signal

        if self.previous is not None:
            signal.signal(signal.SIGINT, signal.SIG_IGN if ignore else self.previous)
            self.previous = None


def _is_interrupt(exc: BaseException, pending: bool) -> bool:
    """Whether ``exc`` is a Ctrl-C: a KeyboardInterrupt, an error whose chain (__cause__,
    __context__) holds one, or any error raised while an interrupt is pending (SystemError from
    a compiled call, or what a library made of it)."""
    if isinstance(exc, (SystemExit, GeneratorExit)):
        return False
    if pending:
        return True
    seen: set[int] = set()
    todo = [exc]
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        todo.extend((e.__cause__, e.__context__))
    return False


_USER_ERRORS: tuple[type[BaseException], ...] = ()
"""The errors a user can cause (one line, exit 2), filled on the first :func:`main`."""


def _user_errors() -> tuple[type[BaseException], ...]:
    global _USER_ERRORS
    if not _USER_ERRORS:
        from mami_drake.control.common import AssumptionViolation, SingularJacobianError
        from mami_drake.mechanisms.base import ClosureError
        from mami_drake.mechanisms.base import MechanismError as ModelError
        from mami_drake.plants.exact import JointLimitExceeded
        from mami_drake.simulation import SimulationDiverged
        from mami_drake.studies.runner import SchedulerUnreachable

        _USER_ERRORS = (CliError, ModelError, ClosureError, AssumptionViolation, SingularJacobianError,
                        SimulationDiverged, JointLimitExceeded, SchedulerUnreachable, ValueError,
                        FileNotFoundError)
    return _USER_ERRORS


def _run(argv: list[str] | None, state: dict) -> int:
    """Parses ``argv`` and runs its command (``state["args"]``: the parsed arguments)."""
    _import_drake()
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else list(argv)))
    state["args"] = args
    if args.func in (_cmd_simulate, _cmd_reproduce, _cmd_check, _cmd_certify, _cmd_montecarlo, _cmd_tradeoff,
                     _cmd_faults, _cmd_robot, _cmd_control) or (
        args.command in ("microstage", "certificate", "robustness")
    ):
        # A fresh checkout compiles the kernels once; it says so first (piped output too).
        # One run compiles only its own law's period; check runs none.
        from mami_drake.warmup import compile_progress, warm_up

        with compile_progress(sys.stderr):  # every kernel compiled says so, here or on its first use
            laws = None
            # Bad input is refused before anything compiles: a place the run cannot write (the
            # command checks it again where it writes), simulate's scenario and payload.
            if getattr(args, "out", None) is not None:
                _writable_place(args.out, what="--out", directory=True)
            if args.func is _cmd_simulate:
                s = _scenario_from_args(args, base=lambda: mechanism_default_scenario(args.mechanism))
                _check_plant_payload(s)
                laws = (s.control.law.name,)
            elif args.func in (_cmd_robot, _cmd_control):
                _lcm_settings(args)  # a bad URL or limit is refused before anything compiles
                s = _scenario_from_args(args)
                _check_plant_payload(s)
                laws = (s.control.law.name,)
            elif args.func in (_cmd_reproduce, _cmd_faults):  # every run on the given payload
                _check_plant_payload(_scenario_from_args(args))
            elif args.command == "certificate":
                from mami_drake.studies.certificate import certificate_base

                _check_plant_payload(certificate_base(duration=args.duration, payload_error=args.payload_error))
            elif args.func in (_cmd_check, _cmd_certify):
                laws = ()
            _refuse_a_payload_error_the_study_replaces(args)
            if args.func is not _cmd_microstage:  # it warms its cases' laws itself, once it knows them
                warm_up(announce=sys.stderr, laws=laws)
            if args.func is _cmd_reproduce:
                # The main command also compiles the end-point stage's kernels, so that every later
                # command (the first results' `microstage --short` among them) finds them cached.
                _warm_up_the_stage(announce=sys.stderr)
            return args.func(args)
    return args.func(args)


_PAYLOAD_ERRORS_OF = {"montecarlo": "draws each run's payload error in [-R, R] (--payload-range)",
                      "tradeoff": "runs each of --payload-errors"}
"""The studies that set each run's payload error themselves (``microstage`` refuses it in its own
command, which warms up later)."""


def _refuse_a_payload_error_the_study_replaces(args) -> None:
    """``--payload-error`` given to a study that replaces it in every run: refused, not ignored."""
    what = _PAYLOAD_ERRORS_OF.get(args.command)
    if what is not None and getattr(args, "payload_error", None) is not None:
        raise CliError(f"{args.command} {what}; --payload-error is simulate's")


def _import_drake() -> None:
    """Imports pydrake with SIGINT held back until it is done: pydrake's initialization catches a
    KeyboardInterrupt, logs "Could not initialize pydrake" with a stack to stderr and fails the
    import, so a Ctrl-C during it waits the second it takes and then interrupts as anywhere else."""
    import signal

    if "pydrake" in sys.modules or not hasattr(signal, "pthread_sigmask"):
        import pydrake  # noqa: F401
        return
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        import pydrake.common  # noqa: F401
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)


def _interrupted(state: dict) -> int:
    """The one line of a command stopped by Ctrl-C, with what a journaled study kept
    (studies/runner.py); returns :data:`INTERRUPTED_EXIT`."""
    args = state.get("args")
    message = getattr(args, "interrupt_message", None) or "interrupted"
    journal = _JOURNALS.get(getattr(args, "func", None))
    if journal and getattr(args, "out", None):
        try:
            from mami_drake.studies.runner import interrupted_message

            message = interrupted_message(Path(args.out) / journal)
        except Exception:  # an unreadable journal: the plain line
            pass
    print(f"mami-drake: {message}", file=sys.stderr, flush=True)
    return INTERRUPTED_EXIT


def main(argv: list[str] | None = None) -> int:
    """Runs the command ``argv`` (None: the program's own arguments, ``sys.argv[1:]``) and
    returns its exit code: 0, 2 after a one-line error (:data:`_USER_ERRORS`), 130 after a
    one-line "interrupted" (Ctrl-C at any moment, :class:`_InterruptFlag`); an unexpected
    internal error propagates with its traceback. Called as the program (``argv`` None), a
    Ctrl-C after the command has finished is ignored: the process is exiting."""
    interrupts = _InterruptFlag()
    interrupts.install()
    state: dict = {}
    try:
        try:
            try:
                code = _run(argv, state)
            finally:
                interrupts.quiet = True  # done (or failing): a Ctrl-C from here is only noted
        except BaseException as exc:
            interrupts.quiet = True
            if _is_interrupt(exc, interrupts.pending):
                return _interrupted(state)
            if isinstance(exc, _user_errors()):
                msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                print(f"mami-drake: error: {msg}", file=sys.stderr)
                return 2
            raise
        if interrupts.pending:  # a Ctrl-C the command swallowed (e.g. in a library's except Exception)
            return _interrupted(state)
        return code
    finally:
        interrupts.restore(ignore=argv is None)


_JOURNALS = {_cmd_montecarlo: "montecarlo.jsonl", _cmd_tradeoff: "tradeoff.jsonl", _cmd_faults: "faults.jsonl",
             _cmd_microstage: "microstage.journal", _cmd_robustness: "robustness.journal"}
"""The journal each study writes in its --out directory (what --resume reads)."""


if __name__ == "__main__":
    sys.exit(main())
