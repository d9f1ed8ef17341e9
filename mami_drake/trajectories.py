"""Desired task trajectories and the workspace check (paper Eqs. 117-119).

:class:`PaperTrajectory` is a Drake source of (u_d, u_d_dot, u_d_ddot) for

    x_d(t) = x_0 + A (1 - cos(2 pi f t)),   y_d(t) = y_0 + A (1 - cos(2 pi f t)),
    theta_d(t) = theta_0                                          (Eqs. 117-119)

with exact derivatives, about an origin (a mechanism's home pose).
:func:`check_workspace` checks before a run, through the mechanism's inverse
kinematics, that the planned motion stays in the workspace with the small joints at
nominal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import LeafSystem

from mami_drake.mechanisms.base import ClosureError, MacroMicroMechanism

__all__ = [
    "InfeasibleMotion",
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
    """Length of the planned motion [s] (0 <= t <= 2); the pose is held afterwards."""

    def __post_init__(self):
        for name in ("amplitude", "frequency", "duration"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"trajectory {name} must be a finite number, got {v!r}")
        if self.frequency <= 0:
            raise ValueError(f"trajectory frequency must be positive, got {self.frequency!r}")
        if self.duration <= 0:
            raise ValueError(f"trajectory duration must be positive, got {self.duration!r}")

    def evaluate(self, t: float, origin=(0.0, 0.0, 0.0)) -> np.ndarray:
        """(u_d, u_d_dot, u_d_ddot) at time t (9)."""
        A, w = self.amplitude, 2.0 * math.pi * self.frequency
        tt = min(max(t, 0.0), self.duration)
        moving = 0.0 <= t <= self.duration
        p = A * (1.0 - math.cos(w * tt))
        v = A * w * math.sin(w * tt) if moving else 0.0
        a = A * w * w * math.cos(w * tt) if moving else 0.0
        x0, y0, th0 = origin
        return np.array([x0 + p, y0 + p, th0, v, v, 0.0, a, a, 0.0])


class PaperTrajectory(LeafSystem):
    """Source of the desired trajectory of Eqs. 117-119.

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
    ratio = np.abs(torques) / limits
    k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    if ratio[k, j] > 1.0:
        names = getattr(mechanism, "actuator_names", None)
        joint = names[j] if names else f"phi[{j}]"
        raise InfeasibleMotion(
            f"the planned motion needs {abs(torques[k, j]):.4g} N m at {joint} (limit {limits[j]:.4g} N m) at "
            f"t={ts[k]:.4g} s (amplitude {trajectory.amplitude:g} m, frequency {trajectory.frequency:g} Hz): "
            "lower them, or raise the limit"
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
            raise exc.prefixed(f"the trajectory leaves the workspace at t={t:.4g} s: ") from exc


class PaperTrajectorySource:
    """The desired motion of Eqs. 117-119 built from Drake's C++ systems (no Python call).

    Each output is (u_d, u_d_dot, u_d_ddot) (9) at t + its time shift: a ``Sine`` of the
    shifted phase gives the motion and its two derivatives exactly,
    A (1 - cos(w (t + shift))) = A + A sin(w t + w shift - pi / 2), a ``Multiplexer`` stacks
    them and an ``Adder`` adds the origin. Unlike :class:`PaperTrajectory` the motion is not
    held after ``duration``; a run never reads it there (a run lasts the planned motion).

    Attributes:
        outputs: name -> output port (``desired``, and the shifted ones asked for).
    """

    def __init__(self, builder, parameters: TrajectoryParameters, origin, shifts: dict[str, float]):
        from pydrake.systems.primitives import Adder, ConstantVectorSource, Multiplexer, Sine

        A, w = parameters.amplitude, 2.0 * math.pi * parameters.frequency
        x0, y0, th0 = (float(v) for v in origin)
        offset = ConstantVectorSource(np.array([x0 + A, y0 + A, th0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
        builder.AddSystem(offset)
        offset.set_name("paper_trajectory_origin")
        self.outputs = {}
        for name, shift in shifts.items():
            if not (math.isfinite(shift) and shift >= 0):
                raise ValueError(f"the time shift of {name} must be a non-negative finite time [s], got {shift!r}")
            phase = w * shift - 0.5 * math.pi
            sine = builder.AddSystem(Sine(np.array([A, A, 0.0]), np.full(3, w), np.full(3, phase)))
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
