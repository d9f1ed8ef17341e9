"""Desired task trajectories and the workspace check (paper Eqs. 117-119).

:class:`PaperTrajectory` is a Drake source of (u_d, u_d_dot, u_d_ddot) for

    x_d(t) = x_0 + A (1 - cos(2 pi f t)),   y_d(t) = y_0 + A (1 - cos(2 pi f t)),
    theta_d(t) = theta_0                                          (Eqs. 117-119)

with exact derivatives, about an origin (a mechanism's home pose); more generally
u_d = u_0 + A d (1 - cos(2 pi f t)) along a direction d (the paper's d = (1, 1, 0)).
The checks read a plan's ``duration``, ``evaluate`` and ``describe`` only, so they take any plan
of :mod:`mami_drake.motions` as well (docs/motions.md).
Before a run, :func:`check_workspace` checks through the mechanism's inverse kinematics that
the planned motion stays in the workspace with the small joints at nominal,
:func:`check_conditioning` that it keeps away from a singular pose of G_l, and
:func:`check_planned_torque` that its feedforward torque is within the actuators' limits.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import LeafSystem

from mami_drake.mechanisms.base import ClosureError, MacroMicroMechanism

__all__ = [
    "InfeasibleMotion",
    "NearSingularMotion",
    "MIN_INVERSE_CONDITION",
    "check_conditioning",
    "planned_conditioning",
    "check_planned_torque",
    "TrajectoryParameters",
    "PaperTrajectory",
    "check_workspace",
]


@dataclass(frozen=True)
class TrajectoryParameters:
    """The paper's desired motion (Eqs. 117-119)."""

    amplitude: float = 0.15
    """A [m] (Eqs. 117-118)."""
    frequency: float = 0.5
    """f [Hz] (section 3.4: 0.5 Hz)."""
    duration: float = 2.0
    """Length of the planned motion [s]: the run's length and the window the up-front checks
    sample (:func:`evaluate` goes on past it, see there)."""
    direction: tuple[float, float, float] = (1.0, 1.0, 0.0)
    """d of u_d = u_0 + A d (1 - cos 2 pi f t) (x, y per metre of A; theta [rad] per metre of
    A): the paper's (1, 1, 0), x and y alike with theta held (Eqs. 117-119)."""

    def __post_init__(self):
        for name in ("amplitude", "frequency", "duration"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"trajectory {name} must be a finite number, got {v!r}")
        try:
            d = np.asarray(self.direction, dtype=float)
        except (TypeError, ValueError):
            d = np.full(1, np.nan)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or not np.any(d != 0.0):
            raise ValueError(
                f"path_direction must be 3 finite numbers, not all zero (dx, dy, dtheta per metre of the "
                f"amplitude), got {self.direction!r}"
            )
        object.__setattr__(self, "direction", tuple(float(v) for v in d))
        if self.frequency <= 0:
            raise ValueError(f"trajectory frequency must be positive, got {self.frequency!r}")
        if self.duration <= 0:
            raise ValueError(f"trajectory duration must be positive, got {self.duration!r}")

    def evaluate(self, t: float, origin=(0.0, 0.0, 0.0), shift: float = 0.0) -> np.ndarray:
        """(u_d, u_d_dot, u_d_ddot) at time t + shift (9): the value of the diagram's source
        (:class:`PaperTrajectorySource`) at time t for that time shift, computed by that source
        (one way of evaluating the motion everywhere, bit for bit: Eigen's vectorized sine
        differs from libm's in the last bit, which the robust law's gain turns into 1e-11 of
        its torque).

        The same formula at every t, before 0 and past ``duration`` too: a sampled controller reads
        the motion up to half a period past the run's end (hold compensation), and holding
        the pose there instead stepped the acceleration from A w^2 to 0 (a 643 N m spike of
        the reference wiring's last torque at t = 2 s). ``duration`` is the length of the
        run and of the window the up-front checks sample."""
        _, context, port = _source_evaluator(self, tuple(float(v) for v in origin), float(shift))
        context.SetTime(float(t))
        return port.Eval(context).copy()

    def describe(self) -> str:
        """The plan's parameters, as a message names them."""
        d = "" if self.direction == (1.0, 1.0, 0.0) else f", path_direction {self.direction}"
        return f"amplitude {self.amplitude:g} m, frequency {self.frequency:g} Hz{d}"


class PaperTrajectory(LeafSystem):
    """Source of the desired trajectory of Eqs. 117-119, or of any plan of
    :func:`mami_drake.motions.make_motion` (it calls ``parameters.evaluate``): the reference
    wiring's source.

    .. pydrake_system::

        name: PaperTrajectory
        output_ports:
        - desired
        - desired_control
        - desired_ahead

    Ports: ``desired``, (u_d, u_d_dot, u_d_ddot) (9) at the time t; ``desired_control``, the
    same at t + ``control_shift`` (only when the shift is positive: a controller sampled at
    an event that precedes the state's time, see simulation.build_diagram); ``desired_ahead``,
    the same at t + control_shift + ``lookahead`` (only when a lookahead is given: what a
    hold-compensated controller needs, docs/hold_compensation.md; a planner knows its own
    trajectory ahead).
    """

    def __init__(
        self,
        parameters: TrajectoryParameters = TrajectoryParameters(),
        origin=(0.0, 0.0, 0.0),
        *,
        lookahead: float | None = None,
        control_shift: float = 0.0,
    ):
        super().__init__()
        self.parameters = parameters
        self.origin = tuple(float(v) for v in origin)
        if not (math.isfinite(control_shift) and control_shift >= 0):
            raise ValueError(f"control_shift must be a non-negative finite time [s], got {control_shift!r}")
        self.desired_output = self.DeclareVectorOutputPort(
            "desired",
            9,
            lambda context, output: output.SetFromVector(
                self.parameters.evaluate(context.get_time(), self.origin)
            ),
            prerequisites_of_calc={self.time_ticket()},
        )
        self.desired_control_output = self.desired_output
        if control_shift > 0:
            self.desired_control_output = self.DeclareVectorOutputPort(
                "desired_control",
                9,
                lambda context, output: output.SetFromVector(
                    self.parameters.evaluate(context.get_time() + control_shift, self.origin)
                ),
                prerequisites_of_calc={self.time_ticket()},
            )
        self.desired_ahead_output = None
        if lookahead is not None:
            if not (math.isfinite(lookahead) and lookahead > 0):
                raise ValueError(f"lookahead must be a positive finite time [s], got {lookahead!r}")
            self.desired_ahead_output = self.DeclareVectorOutputPort(
                "desired_ahead",
                9,
                lambda context, output: output.SetFromVector(
                    self.parameters.evaluate(context.get_time() + control_shift + lookahead, self.origin)
                ),
                prerequisites_of_calc={self.time_ticket()},
            )


class InfeasibleMotion(ValueError):
    """The planned motion needs more torque than the actuators have."""


def planned_torque(mechanism: MacroMicroMechanism, trajectory: TrajectoryParameters, *, origin=None,
                   samples_per_second: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """(t, T_ff): the torque the planned motion needs with the small joints held at nominal.

    At each sample the inverse kinematics gives phi; with phi_s fixed, u_dot = G_l phidot_l and
    u_ddot = G_l phiddot_l + Gdot phidot (Eqs. 2-3), so phidot_l, phiddot_l follow from two
    solves, and T_ff = I* phiddot + N (Eq. 1). It is what any exact tracking law must apply
    along the plan, before feedback.
    """
    origin = mechanism.home_pose if origin is None else origin
    n = max(2, int(math.ceil(trajectory.duration * samples_per_second)) + 1)
    ts = np.linspace(0.0, trajectory.duration, n)
    m, n_macro = mechanism.task_dim, mechanism.n_macro
    torques = np.empty((n, mechanism.n_phi))
    hint = None
    for k, t in enumerate(ts):
        d = trajectory.evaluate(float(t), origin)
        hint = mechanism.inverse(d[:m], hint=hint)
        zero = np.zeros(mechanism.n_phi)
        G_l = mechanism.step(hint.phi, zero, hint).actual.G_l
        phidot = zero.copy()
        phidot[:n_macro] = np.linalg.solve(G_l, d[m : 2 * m])
        step = mechanism.step(hint.phi, phidot, hint)
        phiddot = zero.copy()
        phiddot[:n_macro] = np.linalg.solve(G_l, d[2 * m : 3 * m] - step.actual.Gdot_phidot)
        torques[k] = step.inertia @ phiddot + step.bias
    return ts, torques


def check_planned_torque(mechanism: MacroMicroMechanism, trajectory: TrajectoryParameters, limits, *,
                         origin=None) -> None:
    """Refuses a planned motion whose feedforward torque (:func:`planned_torque`) exceeds an
    actuator's limit anywhere: no controller could track it.

    Raises:
        InfeasibleMotion: naming the joint, the torque needed, its limit and the time.
    """
    limits = np.asarray(limits, dtype=float)
    if not np.any(np.isfinite(limits)):
        return
    ts, torques = planned_torque(mechanism, trajectory, origin=origin)
    if not np.all(np.isfinite(torques)):
        k = int(np.argmax(~np.all(np.isfinite(torques), axis=1)))
        raise InfeasibleMotion(
            f"the planned motion's torque is not finite at t={ts[k]:.4g} s ({trajectory.describe()})"
        )
    ratio = np.abs(torques) / limits
    k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    if ratio[k, j] > 1.0:
        joint = mechanism.actuator_names[j]
        unit = "N" if joint in set(getattr(mechanism, "prismatic_joints", ())) else "N m"  # a slide's is a force
        raise InfeasibleMotion(
            f"the planned motion needs {abs(torques[k, j]):.4g} {unit} at {joint} (limit {limits[j]:.4g} {unit}) at "
            f"t={ts[k]:.4g} s ({trajectory.describe()}): lower them, or raise the limit"
        )


def check_workspace(
    mechanism: MacroMicroMechanism,
    trajectory: TrajectoryParameters,
    *,
    origin=None,
    samples_per_second: float = 200.0,
) -> None:
    """Checks that the planned motion is reachable with the small joints at nominal.

    Args:
        origin: the trajectory's origin; the mechanism's home pose when None.

    Raises:
        ClosureError: naming the first time at which the pose cannot be reached, and why.
    """
    origin = mechanism.home_pose if origin is None else origin
    n = max(2, int(math.ceil(trajectory.duration * samples_per_second)) + 1)
    hint = None
    for t in np.linspace(0.0, trajectory.duration, n):
        u = trajectory.evaluate(float(t), origin)[:3]
        try:
            hint = mechanism.inverse(u, hint=hint)
        except ClosureError as exc:
            raise exc.prefixed(
                f"the trajectory ({trajectory.describe()}) leaves the workspace at t={t:.4g} s: "
            ) from exc


class NearSingularMotion(ValueError):
    """The planned motion passes closer to a singular pose of the macro Jacobian G_l than
    :data:`MIN_INVERSE_CONDITION` allows."""


MIN_INVERSE_CONDITION = 0.06
"""The smallest inverse condition number 1/kappa(G_l) = sigma_min / sigma_max of the macro
Jacobian G_l (u_dot = G_l phidot_l with the small joints at nominal, Eqs. 2-3; task rates in
m/s and rad/s) a planned motion may pass through. At the parallel mechanism's home it is 0.70.

Why 0.06: near a singular pose, accelerating the plate in the weak direction needs joint
accelerations, and so torques, that grow as 1/sigma_min, whatever the plan asks there: the
controller loses the authority to correct an error in that direction. Scanned along eight
straight lines from home (+-x, +-y, +-(x + y), +-(x - y)) to the workspace's edge, the macro
torque that accelerates the plate at the paper's peak acceleration (A (2 pi f)^2 = 1.48 m/s^2)
in its weakest direction rises from 87 N m at home to the macro limit (250 N m) where 1/kappa
is between 0.018 (along +y: leg 1 stretching straight) and 0.051 (along +x); above 0.06 it stays
below the limit on every line (tests/test_singular_path.py checks both). There kappa > 17, 12
times its home value 1.43: a task error in the weak direction costs 12 times the joint motion."""


def planned_conditioning(mechanism: MacroMicroMechanism, trajectory: TrajectoryParameters, *, origin=None,
                         samples_per_second: float = 200.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, u_d, 1/kappa(G_l)) along the planned motion, the small joints at nominal."""
    origin = mechanism.home_pose if origin is None else origin
    n = max(2, int(math.ceil(trajectory.duration * samples_per_second)) + 1)
    ts = np.linspace(0.0, trajectory.duration, n)
    m = mechanism.task_dim
    poses = np.empty((n, m))
    inverse_condition = np.empty(n)
    hint = None
    zero = np.zeros(mechanism.n_phi)
    for k, t in enumerate(ts):
        poses[k] = trajectory.evaluate(float(t), origin)[:m]
        hint = mechanism.inverse(poses[k], hint=hint)
        s = np.linalg.svd(mechanism.step(hint.phi, zero, hint).actual.G_l, compute_uv=False)
        inverse_condition[k] = s[-1] / s[0] if s[0] > 0 else 0.0
    return ts, poses, inverse_condition


def check_conditioning(mechanism: MacroMicroMechanism, trajectory: TrajectoryParameters, *, origin=None,
                       threshold: float = MIN_INVERSE_CONDITION) -> None:
    """Refuses a planned motion that passes closer to a singular pose of G_l than ``threshold``
    (the inverse condition number, :data:`MIN_INVERSE_CONDITION`).

    Raises:
        NearSingularMotion: naming the time, the pose, 1/kappa there and the threshold.
    """
    ts, poses, inverse_condition = planned_conditioning(mechanism, trajectory, origin=origin)
    k = int(np.argmin(inverse_condition))
    if not inverse_condition[k] >= threshold:
        raise NearSingularMotion(
            f"the planned motion passes near a singular pose at t={ts[k]:.4g} s: pose "
            f"{np.array2string(poses[k], precision=4, suppress_small=True)}, inverse condition number of G_l "
            f"{inverse_condition[k]:.3g} below {threshold:g} (home {inverse_condition[0]:.3g}); "
            f"{trajectory.describe()}: lower the amplitude or change path_direction"
        )


@functools.lru_cache(maxsize=64)
def _source_evaluator(parameters: TrajectoryParameters, origin: tuple, shift: float):
    """(diagram, context, output port) of a :class:`PaperTrajectorySource` with the one output
    ``shift`` (the diagram kept with its context)."""
    from pydrake.systems.framework import DiagramBuilder

    builder = DiagramBuilder()
    source = PaperTrajectorySource(builder, parameters, origin, {"desired": shift})
    builder.ExportOutput(source.outputs["desired"], "desired")
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    return diagram, context, diagram.get_output_port(0)


class PaperTrajectorySource:
    """The desired motion of Eqs. 117-119 built from Drake's C++ systems (no Python call).

    Each output is (u_d, u_d_dot, u_d_ddot) (9) at t + its time shift: a ``Sine`` of the
    shifted phase gives the motion and its two derivatives exactly,
    A (1 - cos(w (t + shift))) = A + A sin(w t + w shift - pi / 2), a ``Multiplexer`` stacks
    them and an ``Adder`` adds the origin: the values of :meth:`TrajectoryParameters.evaluate`
    (to rounding: ``sin(w t + phase)`` for ``1 - cos(w t)``), at every t.

    Attributes:
        outputs: name -> output port (``desired``, and the shifted ones asked for).
    """

    def __init__(self, builder, parameters: TrajectoryParameters, origin, shifts: dict[str, float]):
        from pydrake.systems.primitives import Adder, ConstantVectorSource, Multiplexer, Sine

        A, w = parameters.amplitude, 2.0 * math.pi * parameters.frequency
        Ad = A * np.asarray(parameters.direction)
        offset = ConstantVectorSource(np.concatenate([np.asarray(origin, dtype=float) + Ad, np.zeros(6)]))
        builder.AddSystem(offset)
        offset.set_name("paper_trajectory_origin")
        self.outputs = {}
        for name, shift in shifts.items():
            if not (math.isfinite(shift) and shift >= 0):
                raise ValueError(f"the time shift of {name} must be a non-negative finite time [s], got {shift!r}")
            phase = w * shift - 0.5 * math.pi
            sine = builder.AddSystem(Sine(Ad, np.full(3, w), np.full(3, phase)))
            sine.set_name(f"paper_trajectory_{name}_sine")
            mux = builder.AddSystem(Multiplexer([3, 3, 3]))
            mux.set_name(f"paper_trajectory_{name}_stack")
            add = builder.AddSystem(Adder(2, 9))
            add.set_name(f"paper_trajectory_{name}")
            for i in range(3):
                builder.Connect(sine.get_output_port(i), mux.get_input_port(i))
            builder.Connect(mux.get_output_port(0), add.get_input_port(0))
            builder.Connect(offset.get_output_port(0), add.get_input_port(1))
            self.outputs[name] = add.get_output_port(0)
