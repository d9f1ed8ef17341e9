"""A fast end-point loop: the micro stage's bandwidth put to work (and the baseline's macro loop).

The paper's laws run at 1 kHz on the joint encoders. What the encoders cannot see (the
macro transmissions' deflection, their transmission error, the first hold's miss) stays in
the plate's error. :class:`EndpointLoop` closes a second, faster loop on the end-point
sensor (:mod:`mami_drake.control.endpoint_sensor`) and drives it through a chosen group of
joints:

- ``joints="micro"`` (the micro loop): the micro joints, through the micro Jacobian. The micro
  stage is light and stiff (its joints act on the plate directly, with nothing compliant in
  between), so the loop can run at hundreds of hertz;
- ``joints="macro"`` (the baseline's end-point loop): the macro joints, with the micro joints
  held at nominal by a stiff joint servo (``lock_micro``). Its bandwidth is capped by the
  macro transmissions' first mode, which sits between the motors and the plate.

The loop is the last stage before the plant: it reads the 1 kHz law's held actuation
(``law_actuation``), adds its correction, clips the sum to the torque limits and knows what
it actually applied (anti-windup, below).

Timing. Drake evaluates the events of one instant together: each discrete update reads the
inputs as they were before that instant's events. At a 1 kHz instant t_k the law's update and
the loop's read the same pre-event values, so a loop that latched the sum law + correction in
its state (as this one did) would apply the law's sample of t_k only from its own next sample,
t_k + h, and one loop more in the chain (the centring loop before the micro loop) would add
another h: 0.2 ms in the micro-stage pipeline, and no law torque at all over [0, h). That was
the wiring, not a drive's transport delay: the loops' own corrections reached the plant at
their sample instant, and the law's hold compensation places its torque at the middle of a
hold that starts at t_k. So only the correction (and the feed-forward) is latched; the
``actuation`` port is clip(the law's current torque + the latched correction), a feedthrough of
``law_actuation`` alone, and a new law sample reaches the plant at its own instant through any
number of loops. What depends on the torque the plant received over [t_k-1, t_k) (the
anti-windup's applied acceleration, the model period's mean torque, the clipping that gates
the harmonics' learning) is taken when that interval closes, at t_k, from the torque before the
loop in force over it and what was latched at t_k-1: exact whether or not the law changed at
t_k-1, and whatever the rounding of the event times (``law_interval``, :meth:`EndpointLoop._interval_input`).
The sensor's latency L (below) is physical and stays.

Per sample t_k (period h, from :class:`EndpointLoopSettings`):

1. Every ``model_every`` samples (1 kHz) the controller's model at the encoders gives the
   task Jacobian G and I*(phi); the loop's mobility B = G I*^-1 S (task acceleration per unit
   torque of the driving joints S, the other joints free) and W = B^-1. W is the "micro
   Jacobian with the nominal plate mass": the torques that give a task acceleration. With the
   micro joints locked (``lock_micro``) the mobility is G_l (I*_ll)^-1 instead: a locked joint
   transmits the macro's motion to the plate, a free one absorbs it.
2. The reading y (taken at t_k - L, L the sensor's latency) against the desired motion of
   that time (its second-order Taylor expansion from t_k: error L^3 |u_d'''| / 6, 2e-13 m on
   the paper's motion at L = 0.1 ms) gives the measured error e_m = y - u_d(t_k - L).
3. An extended state observer per task axis, x = (e, e_dot, d) with d the acceleration the
   loop does not command (the 1 kHz law's imperfection, the macro's deflection dynamics),
   corrects its estimate of t_k - L with e_m and predicts it forward to t_k with the task
   accelerations the loop applied over the latency (a Smith predictor on the measured
   delay). Its three poles sit at z = exp(-omega_o h).
4. The command a = -omega_c^2 e - 2 zeta omega_c e_dot - d (critically damped at zeta = 1;
   the estimate of d cancels the disturbance, which is the loop's integral action), and the
   correction T_c = W a on the driving joints.
4b. Known harmonics (``harmonics``, e.g. the macro gears' transmission error, twice per
   wave-generator turn: its phase psi = 2 N theta_j is known from the motor encoder, its
   amplitude and phase at the plate are not, and they change with the speed as the harmonic
   sweeps through the gears' torsional mode): an adaptive feed-forward cancellation per task
   axis and harmonic, a_h = alpha cos psi + beta sin psi added to a. The observer is told it
   (it is in the applied acceleration), so the loop's response to it is the closed loop's
   P(j w) = 1 / (omega_c^2 - w^2 + j 2 zeta omega_c w) at w = dpsi/dt; the coefficients descend
   the gradient of e_hat^2 / 2 through P's phase, scaled by 1 / |P| so that each converges as
   exp(-t / tau) at every frequency (the averaged dynamics). The observer's triple pole,
   however fast, leaves a 25 Hz disturbance at a third of its size (40 Hz loop); the
   cancellation removes it where it is, without raising the loop's noise bandwidth. The
   learning holds while the reading is invalid or the torques clip, and for tau after (the
   learnt cancellation goes on, frozen).
   With ``harmonic_displacement`` (an option, off by default) the coefficients are the harmonic's displacement
   at the plate, not the acceleration that cancels it: the loop adds R (psi'^2 - j psi'') times
   them (phasors), psi'^2 - j psi'' the displacement's acceleration from the encoder's rate
   and its low-passed difference, R = N / Delta the share of a disturbance the observer leaves
   (it is told the cancellation, so the cancellation need only take out that share; R of the
   signed frequency, so it turns with the direction of rotation), and the learning steps through
   P R (psi'^2 - j psi''). The coefficients then stand for the same thing at every speed and
   in either direction (below the gears' torsional mode, where a transmission error is a
   displacement), and the cancellation is applied at every speed, through the velocity
   reversals, with the learning held below f_min. As the acceleration (False) they stand for
   R(j w) w^2 at the frequency they were learnt at, fade out below 2 f_min, and come back
   after a reversal turned by twice R's phase (about 1.1 rad at 25 Hz on the 40 Hz loop).
5. Stroke awareness (``joints="micro"``): each micro joint has a usable stroke, the
   fraction ``stroke_fraction`` of its range about nominal. Beyond it a stiff barrier
   torque (omega_b, critically damped, on the joint's own inertia) holds the joint, the loop's
   own torque on that joint is faded out where it points outward (it grows with a plate error the
   stage cannot take up, and would overpower any finite barrier), and the loop reports
   ``at_stroke_limit``. The outward push fades out linearly over half the margin between the
   usable stroke and the joint's range (gone before the range; continuous at the stroke, so the
   joint does not chatter across it). Anti-windup: the observer is fed the task acceleration
   of the torque actually applied (the barrier and the torque limits included), so its d
   estimates the true disturbance and nothing accumulates while the stage is held: the loop
   resumes tracking as soon as the demand is back inside the stroke.
6. Dropouts: while the sensor's ``valid`` is 0 the loop falls back to the encoders: y is
   replaced by the encoder pose u_enc(t_k - L) plus the last offset y - u_enc seen
   (low-passed over ``offset_filter_time``), i.e. the deflection the encoders cannot see,
   frozen. When readings return, the loop takes them up again.

7. The payload regression's data (the ``payload_regression`` output, read by the 1 kHz law's
   payload estimator with ``EstimatorSettings.regression`` "endpoint", docs/adaptive.md section 6).
   The encoders (even deflection-corrected) miss the gears' deflection, transmission error and
   torsional ringing, whose acceleration is as large as the motion's; the reading sees them. Per
   sample the link angles at the reading's time t - L are the encoders' of that time plus, on the
   macro joints, G_l^-1 (y - u_enc(t - L)). Over each model period, shifted to end one sample
   before the law's instant (the law reads the loop's state before that instant's update), the
   loop takes their trapezoidal mean P_k and the mean torque the plant received over the same
   span, W_k (feed-forward left out, as ``period_torque``: the intervals D samples back). At the
   window's end it gives the estimator the sample of the window before, centred on it:
   a = (P_k - 2 P_k-1 + P_k-2) / T^2 (T the model period), the torque W_k-1, the angles P_k-1 and
   the rate (P_k - P_k-2) / (2 T); valid once three clean windows are in (no dropout over them).
   Its noise (the reading's, differenced twice) is what the estimator's low-pass
   (``EstimatorSettings.endpoint_filter``) is for.

The encoder pose between model updates is u_enc = u_ref + G_ref (phi - phi_ref) (first order
in the angles moved over one model period: about |f''| |delta phi|^2 / 2, 0.1 um on the
paper's motion).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from mami_drake.control.callbacks import weak
from mami_drake.control.endpoint_sensor import EndpointSensorSettings, PoseKinematics
from mami_drake.mechanisms.base import PLANAR_TASK_DIM, MacroMicroMechanism

__all__ = ["EndpointLoop", "EndpointLoopSettings", "observer_gain", "DIAGNOSTICS", "diagnostics_slices",
           "regression_size"]

JOINT_GROUPS = ("micro", "macro")


def regression_size(n: int) -> int:
    """Size of the ``payload_regression`` output for n_phi = n: (a, torque, phi, phidot) (n each) and
    the flag valid (step 7 of the module docstring)."""
    return 4 * n + 1


def _positive(name: str, v) -> float:
    if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class EndpointLoopSettings:
    """An end-point loop's joints, rate and gains (defaults: the micro loop; docs/micro_stage.md)."""

    joints: str = "micro"
    """"micro": drive the micro joints (the micro loop); "macro": the macro joints (the
    macro-alone baseline's end-point loop)."""
    period: float = 1e-4
    """Sample period [s] (10 kHz)."""
    bandwidth: float = 40.0
    """omega_c / 2 pi [Hz]: the double pole of the error dynamics at -omega_c."""
    damping: float = 1.0
    """zeta of the error dynamics."""
    observer_ratio: float = 3.0
    """omega_o / omega_c: the observer's triple pole, this much faster than the loop."""
    model_period: float = 1e-3
    """How often the model (G, I* at the encoders) is refreshed [s]: a whole number of periods."""
    stroke_fraction: float = 0.8
    """Usable fraction of each micro joint's range about nominal (joints="micro")."""
    barrier_bandwidth: float = 200.0
    """omega_b / 2 pi [Hz] of the barrier holding a micro joint at its usable stroke."""
    lock_micro: bool = False
    """Hold the micro joints at nominal with a stiff joint servo (the macro-alone baseline)."""
    lock_bandwidth: float = 200.0
    """omega_l / 2 pi [Hz] of that servo (critically damped, on each joint's own inertia)."""
    lock_servo: bool = True
    """With ``lock_micro``: hold the micro joints by that servo; False: the plant holds them
    by a mechanical lock (ActuatedPlant's ``locked_joints``) and the loop adds no torque there."""
    offset_filter_time: float = 5e-3
    """Time constant [s] of the low-pass on the offset (reading - encoder pose) kept for a dropout."""
    track: str = "plate"
    """What the loop drives to the desired motion: "plate", the plate's measured pose, or
    "virtual", the virtual end effector f(phi_l, phi_s0) of the paper's e_bar (Eq. 13), i.e. the
    reading minus the micro joints' part G_s (phi_s - phi_s0) at the encoders (first order). A
    macro loop on "virtual" keeps the micro joints near nominal while a micro loop holds the
    plate: it offloads the micro stroke to the macro robot."""
    command_filter: float = 0.0
    """omega_f / 2 pi [Hz] of a low-pass on the loop's task-acceleration command a (step 4): two
    first-order sections in cascade (a critically damped double pole at -omega_f), e.g. to keep
    a slow centring loop's command off the macro transmissions' ~20 Hz torsional mode
    (docs/micro_stage.md section 5); 0: none (a goes to the joints unfiltered)."""
    harmonics: tuple[tuple[int, float], ...] = ()
    """Periodic disturbances to cancel (step 4b of the module docstring): pairs (j, c), the phase
    psi = c theta_j of a known harmonic of joint j's encoder angle theta_j [c: rad per rad], e.g.
    a strain-wave gear's transmission error at twice the wave-generator angle, c = 2 N
    (:func:`transmission_error_harmonics`); its amplitude and phase at the plate are learnt
    online. (): none."""
    harmonic_time: float = 0.05
    """tau [s]: the time constant of each harmonic's learnt amplitude (the adaptation's averaged
    rate, 1 / tau, at every frequency). The averaging behind it needs the learning slower than
    the harmonic itself: with three harmonics at nearly one frequency (the macro joints' gears)
    their rates add, and tau = 20 ms with f_min = 5 Hz drove the paper's mechanism unstable
    (docs/micro_stage.md section 5); 30-100 ms gave the same plate error to 3 %."""
    harmonic_min_frequency: float = 10.0
    """f_min [Hz]: a harmonic is learnt only above f_min (its learning rate faded in linearly from
    f_min to 2 f_min, held below): slower than that the observer's disturbance estimate already
    cancels it (the 40 Hz loop leaves a 15 Hz disturbance at a twelfth), and the learning would
    not be slower than the harmonic. Below f_min the cancellation itself goes on with the
    coefficients frozen (``harmonic_displacement``), or fades out with the learning (False)."""
    harmonic_displacement: bool = False
    """True: each harmonic's learnt coefficients (alpha, beta) are a displacement at the plate,
    y = alpha cos psi + beta sin psi, what a gear's transmission error is below the gears'
    torsional mode, and the loop adds the task acceleration that cancels it,
    a_h = -y'' = psi'^2 (alpha cos psi + beta sin psi) + psi'' (alpha sin psi - beta cos psi),
    with psi' from the encoder's rate and psi'' from its low-passed difference
    (``harmonic_acceleration_time``). The cancellation follows the harmonic's speed by itself (as
    psi'^2: the learning tracks only what the torsional mode changes of the plate's amplitude,
    not the speed's square), and it is applied at every speed, through the velocity reversals,
    with the learning held below f_min (the learnt displacement kept, frozen). False: (alpha,
    beta) are the acceleration itself, a_h = alpha cos psi + beta sin psi, faded out below
    2 f_min with the learning (the default). Measured (docs/micro_stage.md section 7): True takes
    the paper's mechanism's (b) from 1.31 to 1.23 um with the observer at 4x, but costs the
    industrial one 1.35 -> 1.48 um, and on a 1 arcmin transmission error it is no better than
    False (1.90 / 1.74 against 1.73 / 1.84 um on two motions); so it is off by default."""
    harmonic_acceleration_time: float = 0.01
    """[s] The time constant of each of the two first-order low-passes (in cascade) on the
    encoder rate's difference that gives psi'' (``harmonic_displacement``): the motion's
    acceleration passes (a 0.5-1 Hz motion, lagged 2 x 10 ms), the motor side's ringing at the
    gears' ~20 Hz mode is cut 17x."""
    enabled: bool = True
    """False: no end-point correction (the loop passes the law's torque through, with the
    micro lock if asked): the laws alone, on the same wiring."""

    def __post_init__(self):
        if self.joints not in JOINT_GROUPS:
            raise ValueError(f"endpoint_loop.joints must be one of {JOINT_GROUPS}, got {self.joints!r}")
        if self.track not in ("plate", "virtual"):
            raise ValueError(f"endpoint_loop.track must be 'plate' or 'virtual', got {self.track!r}")
        for name in ("period", "bandwidth", "damping", "observer_ratio", "model_period", "barrier_bandwidth",
                     "lock_bandwidth", "offset_filter_time", "harmonic_time", "harmonic_min_frequency",
                     "harmonic_acceleration_time"):
            _positive(f"endpoint_loop.{name}", getattr(self, name))
        cf = self.command_filter
        if isinstance(cf, bool) or not (isinstance(cf, (int, float)) and math.isfinite(cf) and cf >= 0):
            raise ValueError(f"endpoint_loop.command_filter must be a finite number >= 0 [Hz] (0: none), got {cf!r}")
        f = self.stroke_fraction
        if isinstance(f, bool) or not (isinstance(f, (int, float)) and 0 < f <= 1):
            raise ValueError(f"endpoint_loop.stroke_fraction must be in (0, 1], got {f!r}")
        r = self.model_period / self.period
        if round(r) < 1 or abs(r - round(r)) > 1e-9 * r:
            raise ValueError(
                f"endpoint_loop.model_period {self.model_period:g} s must be a whole number of periods "
                f"({self.period:g} s)"
            )
        nyquist = 0.5 / self.period
        fastest = max(self.bandwidth * self.observer_ratio, self.barrier_bandwidth, self.lock_bandwidth,
                      self.command_filter)
        if 2 * math.pi * fastest * self.period >= 1.0:
            raise ValueError(
                f"endpoint_loop: the fastest pole ({fastest:g} Hz) must satisfy omega h < 1 at the "
                f"{1 / self.period:g} Hz rate (Nyquist {nyquist:g} Hz): the sampled loop cannot place it"
            )
        if not isinstance(self.harmonics, tuple):
            raise ValueError(f"endpoint_loop.harmonics must be a tuple of (joint, rad per rad) pairs, got "
                             f"{self.harmonics!r}")
        for pair in self.harmonics:
            ok = isinstance(pair, tuple) and len(pair) == 2
            if ok:
                j, c = pair
                ok = (isinstance(j, int) and not isinstance(j, bool) and j >= 0 and not isinstance(c, bool)
                      and isinstance(c, (int, float)) and math.isfinite(c) and c > 0)
            if not ok:
                raise ValueError(f"endpoint_loop.harmonics: each entry must be (a joint index >= 0, a positive "
                                 f"finite phase rate [rad per rad]), got {pair!r}")
        for name in ("lock_micro", "lock_servo", "enabled", "harmonic_displacement"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"endpoint_loop.{name} must be true or false, got {getattr(self, name)!r}")

    @property
    def model_every(self) -> int:
        return int(round(self.model_period / self.period))

    @property
    def omega(self) -> float:
        return 2.0 * math.pi * self.bandwidth


def _eso_matrices(h: float):
    """(A, Bu, C) of the per-axis discrete model x = (e, e_dot, d), input a (the commanded
    acceleration), acceleration = a + d held over the period."""
    A = np.array([[1.0, h, 0.5 * h * h], [0.0, 1.0, h], [0.0, 0.0, 1.0]])
    Bu = np.array([0.5 * h * h, h, 0.0])
    C = np.array([1.0, 0.0, 0.0])
    return A, Bu, C


def observer_gain(h: float, omega_o: float) -> np.ndarray:
    """The current-estimator gain L (3) placing the poles of (I - L C) A at exp(-omega_o h) (triple).

    Ackermann's formula on the pair (A^T, A^T C^T): with the estimate corrected after the
    prediction, x+ = x- + L (y - C x-), the error evolves as (I - L C) A.
    """
    A, _, C = _eso_matrices(h)
    z = math.exp(-omega_o * h)
    # Characteristic polynomial (s - z)^3 evaluated at the matrix.
    Ad = A.T
    Bd = (C @ A).reshape(3, 1)  # (I - L C) A = A - L (C A): dual pair (A^T, (C A)^T)
    ctrb = np.hstack([Bd, Ad @ Bd, Ad @ Ad @ Bd])
    I3 = np.eye(3)
    phi = (Ad - z * I3) @ (Ad - z * I3) @ (Ad - z * I3)
    K = np.array([0.0, 0.0, 1.0]) @ np.linalg.solve(ctrb, phi)
    return K.copy()


DIAGNOSTICS = (
    ("e_measured", PLANAR_TASK_DIM),
    ("e_estimate", PLANAR_TASK_DIM),
    ("e_dot_estimate", PLANAR_TASK_DIM),
    ("disturbance", PLANAR_TASK_DIM),
    ("correction", None),  # n_phi: the loop's torque (phi order), barrier and lock included
    ("actuation_total", None),  # n_phi: what the plant receives (phi order)
    ("at_stroke_limit", 1),
    ("valid", 1),
    ("saturated", 1),
)
"""The loop's diagnostics vector, in order (None: n_phi entries)."""


def diagnostics_slices(n_phi: int) -> dict[str, slice]:
    """Where each of :data:`DIAGNOSTICS` lies in the loop's diagnostics vector (and in a logged
    row of it) for a mechanism of ``n_phi`` joints."""
    out, at = {}, 0
    for name, size in DIAGNOSTICS:
        size = n_phi if size is None else size
        out[name] = slice(at, at + size)
        at += size
    return out


class EndpointLoop(LeafSystem):
    """An end-point loop on the end-point sensor, the last stage before the plant.

    .. pydrake_system::

        name: EndpointLoop
        input_ports:
        - state
        - law_actuation
        - desired
        - pose
        - valid
        - feedforward (optional)
        - law_interval (optional)
        output_ports:
        - actuation
        - interval_actuation
        - diagnostics
        - period_torque
        - payload_regression

    - ``state``: the plant state the encoders give (q, v): phi and phidot are read, the rest
      warm-starts the model's closure. With compliant macro joints, the motor-side angles.
    - ``law_actuation`` (n_phi): the 1 kHz law's held torque, in the plant's actuator order.
    - ``desired`` (3 task_dim): (u_d, u_d_dot, u_d_ddot) at the sample instant.
    - ``pose`` (task_dim), ``valid`` (1): the end-point sensor's reading and its flag.
    - ``feedforward`` (n_phi, actuator order; unconnected: none): added to the law's torque
      (the nominal friction and rotor-inertia feed-forward of
      :class:`~mami_drake.control.macro_compensation.MacroCompensation`).
    - ``law_interval`` (n_phi, actuator order; unconnected: derived from ``law_actuation``, which
      must then be the 1 kHz law's): the torque before this loop over the current interval, from
      the loop before it (its ``interval_actuation``).
    - ``actuation`` (n_phi): clip(the law's current torque + the correction and feed-forward
      latched at the last sample) to the torque limits, actuator order (feedthrough of
      ``law_actuation`` only: the law's new sample reaches the plant at its instant).
    - ``interval_actuation`` (n_phi): the same over the current interval [t_k-1, t_k), free of
      the event times' rounding (:meth:`_interval_input`): what a loop after this one accounts.
    - ``diagnostics``: :data:`DIAGNOSTICS` of the last sample; ``correction``,
      ``actuation_total`` and ``saturated`` are those of the torque the plant receives over the
      current interval.
    - ``period_torque`` (n_phi, phi order): the mean torque the plant received (feed-forward
      left out) over a model period (``model_period``, the 1 kHz law's period): the one that
      ends with the current interval at the law's instants, else the last complete one. The
      law's payload estimator regresses on it (SampledMamiController's ``applied_torque`` input).
    - ``payload_regression`` (:func:`regression_size`, phi order): the payload estimator's sample of
      the end-point regression (step 7 of the module docstring): (a, torque, phi, phidot, valid);
      SampledMamiController's ``endpoint_regression`` input.

    State (discrete, updated every ``settings.period`` from ``offset``, and by a forced update: a
    loop by hand forces each sample; the compiled sample, :attr:`compiled`, where the mechanism has
    a compiled step, :meth:`compute` the reference): the diagnostics and
    the loop's memory: the latched correction and feed-forward, the observer's estimate (3 x 3) at t_k - L, the
    applied task accelerations of the last D + 1 samples, the encoder poses of the last D,
    the model's reference (u_ref, phi_ref, G_ref, W, the joints' inertia diagonal), the
    dropout offset and the harmonics' learnt coefficients (with their learning's hold count).

    Args:
        settings: the loop; sensor: the end-point sensor's settings (its latency L = D h).
        model: the controller's model (nominal payload).
        torque_limits: each joint's limit in phi's order (inf: none).
        offset: first sample time [s].
    """

    def __init__(
        self,
        *,
        settings: EndpointLoopSettings,
        sensor: EndpointSensorSettings,
        model: MacroMicroMechanism,
        torque_limits=None,
        offset: float = 0.0,
    ):
        super().__init__()
        if not isinstance(settings, EndpointLoopSettings):
            raise ValueError(f"settings must be EndpointLoopSettings, got {settings!r}")
        if not isinstance(sensor, EndpointSensorSettings):
            raise ValueError(f"sensor must be EndpointSensorSettings, got {sensor!r}")
        ratio = sensor.period / settings.period
        if abs(ratio - 1.0) > 1e-9:
            raise ValueError(
                f"the end-point sensor's period {sensor.period:g} s must equal the loop's {settings.period:g} s"
            )
        self.settings = settings
        self.sensor = sensor
        self.model = model
        n = model.n_phi
        m = model.task_dim
        if m != PLANAR_TASK_DIM:
            raise ValueError(f"the end-point loop needs a planar task (3 coordinates), got {m}")
        self._n, self._m = n, m
        nm = model.n_macro
        self._driven = np.arange(nm, n) if settings.joints == "micro" else np.arange(nm)
        if len(self._driven) != m:
            raise ValueError(
                f"the {settings.joints} joints ({len(self._driven)}) must match the task's {m} coordinates "
                "(a square mobility B = G I*^-1 S)"
            )
        self._micro = np.arange(nm, n)
        self._macro = np.arange(nm)
        bad = [j for j, _ in settings.harmonics if j >= n]
        if bad:
            raise ValueError(f"endpoint_loop.harmonics: joint index {bad[0]} is not one of the {n} joints")
        self._harm_joint = np.array([j for j, _ in settings.harmonics], dtype=int)
        self._harm_rate = np.array([c for _, c in settings.harmonics], dtype=float)
        self._actuator_phi = np.asarray(model.actuator_phi_indices, dtype=int)
        limits = np.full(n, np.inf) if torque_limits is None else np.asarray(torque_limits, dtype=float)
        if limits.shape != (n,) or np.any(np.isnan(limits)) or np.any(limits <= 0):
            raise ValueError(f"torque_limits must be {n} positive numbers (inf: none), got {torque_limits!r}")
        self.torque_limits = limits
        phi0 = np.asarray(model.phi0, dtype=float)
        lo = np.asarray(model.phi_lower, dtype=float)[self._micro]
        hi = np.asarray(model.phi_upper, dtype=float)[self._micro]
        s0 = phi0[self._micro]
        f = settings.stroke_fraction
        self.stroke_lower = np.where(np.isfinite(lo), s0 + f * (lo - s0), -np.inf)
        self.stroke_upper = np.where(np.isfinite(hi), s0 + f * (hi - s0), np.inf)
        """The micro joints' usable stroke [rad] (phi's micro order)."""
        # Past the usable stroke the loop's outward push fades out over half the margin left to
        # the joint's range (step 5): gone before the range, continuous at the stroke.
        self._fade_upper = np.where(np.isfinite(hi), 0.5 * (hi - self.stroke_upper), np.inf)
        self._fade_lower = np.where(np.isfinite(lo), 0.5 * (self.stroke_lower - lo), np.inf)
        self._phi0 = phi0
        h = settings.period
        self._h = h
        self._A, self._Bu, _ = _eso_matrices(h)
        self._L = observer_gain(h, settings.observer_ratio * settings.omega)
        self._D = sensor.delay_samples
        self._kin = PoseKinematics(model)
        w = settings.omega
        self._kp, self._kd = w * w, 2.0 * settings.damping * w
        self._wo = settings.observer_ratio * w
        self._alpha = 1.0 - math.exp(-h / settings.offset_filter_time)
        # The command low-pass: each section y += beta (input - y), beta = 1 - exp(-omega_f h).
        self._beta = 1.0 - math.exp(-2.0 * math.pi * settings.command_filter * h) if settings.command_filter else 0.0
        # psi'' (harmonic_displacement): each of the two sections y += gamma (input - y).
        self._gamma = 1.0 - math.exp(-h / settings.harmonic_acceleration_time)
        D = self._D
        # Memory layout.
        lay = {}
        at = 0
        for name, size in (
            ("x", 3 * m), ("a_ring", (D + 1) * m), ("u_enc_ring", D * m), ("u_ref", m), ("phi_ref", n),
            ("G_ref", m * n), ("W", m * m), ("inertia_diag", n), ("offset", m), ("count", 1),
            ("u_d", m), ("window_sum", n), ("window_mean", n), ("a_filter", 2 * m),
            ("harmonic", 2 * m * len(settings.harmonics)), ("harmonic_hold", 1),
            ("learnt", 2 * m * len(settings.harmonics)), ("harmonic_rate", 3 * len(settings.harmonics)),
            ("ok", 1), ("correction", n), ("ff", n),
            ("law_seen", n),
            # The payload regression's data (step 7): the reading's encoder angles of the last D
            # samples, the last closed interval's torque and the D before it, the open window's
            # sums, the last three windows' mean angles, the last two windows' mean torques, the
            # windows counted, the samples left before the data are clean again, and the output.
            ("phi_ring", D * n), ("reg_tau", n), ("reg_tau_ring", D * n), ("reg_psum", n), ("reg_pstart", n),
            ("reg_tsum", n), ("reg_P", 3 * n), ("reg_W", 2 * n), ("reg_windows", 1), ("reg_bad", 1),
            ("regression", regression_size(n)),
        ):
            lay[name] = slice(at, at + size)
            at += size
        self._lay = lay
        self.memory_size = at
        self.diagnostics_layout = tuple((name, n if size is None else size) for name, size in DIAGNOSTICS)
        size = sum(s for _, s in self.diagnostics_layout)
        nx = model.num_positions + model.num_velocities
        self.state_input = self.DeclareVectorInputPort("state", nx)
        self.law_actuation_input = self.DeclareVectorInputPort("law_actuation", n)
        self.desired_input = self.DeclareVectorInputPort("desired", 3 * m)
        self.pose_input = self.DeclareVectorInputPort("pose", m)
        self.valid_input = self.DeclareVectorInputPort("valid", 1)
        self.feedforward_input = self.DeclareVectorInputPort("feedforward", n)
        self.law_interval_input = self.DeclareVectorInputPort("law_interval", n)
        self._diagnostics_state = self.DeclareDiscreteState(size)
        self._memory_state = self.DeclareDiscreteState(at)
        self._scratch = self.DeclareCacheEntry(
            "model_scratch",
            ValueProducer(allocate=lambda: AbstractValue.Make(model.make_scratch()), calc=lambda c, v: None),
            {self.nothing_ticket()},
        )
        self.DeclarePeriodicDiscreteUpdateEvent(h, float(offset), weak(self._update))
        self.DeclareInitializationDiscreteUpdateEvent(weak(self._initialize))
        # The outputs are the law's current torque plus what the loop latched at its last sample:
        # feedthrough of ``law_actuation`` alone (its source is the law's held state, so a new law
        # sample reaches the plant at its own instant), never of the other inputs.
        law_ticket = self.input_port_ticket(self.law_actuation_input.get_index())
        mem_ticket = self.discrete_state_ticket(self._memory_state)
        diag_ticket = self.discrete_state_ticket(self._diagnostics_state)
        interval_ticket = self.input_port_ticket(self.law_interval_input.get_index())
        tickets = {law_ticket, interval_ticket, mem_ticket}
        self.actuation_output = self.DeclareVectorOutputPort(
            "actuation", BasicVector(n), weak(self._calc_actuation), {law_ticket, mem_ticket})
        self.interval_actuation_output = self.DeclareVectorOutputPort(
            "interval_actuation", BasicVector(n), weak(self._calc_interval_actuation), tickets)
        self.diagnostics_output = self.DeclareVectorOutputPort(
            "diagnostics", BasicVector(size), weak(self._calc_diagnostics), tickets | {diag_ticket})
        self.period_torque_output = self.DeclareVectorOutputPort(
            "period_torque", BasicVector(n), weak(self._calc_period_torque), tickets)
        self.payload_regression_output = self.DeclareVectorOutputPort(
            "payload_regression", BasicVector(regression_size(n)), weak(self._calc_payload_regression), {mem_ticket})
        sl = self.diagnostics_slices()
        self._received_slices = (sl["correction"], sl["actuation_total"], sl["saturated"])
        # The same update on demand, for a loop that is not Drake's Simulator (a robot's 10 kHz loop).
        self.DeclareForcedDiscreteUpdateEvent(weak(self._update))
        self._pack_compiled()

    def _pack_compiled(self) -> None:
        """The compiled sample (:mod:`mami_drake.kernels.endpoint`) where the loop and its mechanism
        have one: ``self.compiled`` is (MF, MI, LF, LI), else None (the Python path: the
        mechanism has no compiled step, or macro joints that do not
        match the task's coordinates, which the regression's square solve needs)."""
        from mami_drake.kernels.mechanism import KernelUnavailable

        self.compiled = None
        s, n, m = self.settings, self._n, self._m
        if self._kin.kernel is None or len(self._macro) != m:
            return
        if sorted(self._actuator_phi.tolist()) != list(range(n)):
            return
        from mami_drake.kernels.endpoint import NUM_SCALARS, pack_loop
        from mami_drake.plants.actuated import state_indices

        try:
            kernel = self.model.compiled_kernel()
        except KernelUnavailable:
            return
        iq, iv = state_indices(self.model)
        scalars = np.zeros(NUM_SCALARS)
        scalars[:] = [self._h, self.sensor.latency, self._alpha, self._beta, self._kp, self._kd, s.harmonic_time,
                      s.harmonic_min_frequency, 2.0 * math.pi * s.lock_bandwidth, 2.0 * math.pi * s.barrier_bandwidth,
                      1.0 if s.harmonic_displacement else 0.0, self._wo, self._gamma]
        LF, LI = pack_loop(
            n=n, m=m, D=self._D, every=s.model_every, harm_joint=self._harm_joint, nmacro=len(self._macro),
            nq=self.model.num_positions, enabled=s.enabled, command_filter=bool(s.command_filter),
            lock_micro=s.lock_micro, lock_servo=s.lock_servo, micro_joints=s.joints == "micro",
            virtual=s.track == "virtual", driven=self._driven, actuator_phi=self._actuator_phi, iq=iq, iv=iv,
            layout=self._lay, scalars=scalars, A=self._A, Bu=self._Bu, Lg=self._L, limits=self.torque_limits,
            phi0=self._phi0, stroke_lower=self.stroke_lower, stroke_upper=self.stroke_upper,
            fade_lower=self._fade_lower, fade_upper=self._fade_upper, harm_rate=self._harm_rate)
        self.compiled = (kernel.MF, kernel.MI, LF, LI)
        self._zeros = np.zeros(n)

    def compiled_compute(self, plant_state, law_actuation, desired, pose, valid, memory, *, feedforward=None,
                         law_interval=None):
        """:meth:`compute` on the compiled path (same arguments and result: (actuation,
        diagnostics, new memory)); ValueError where the loop has none or the sample fails."""
        if self.compiled is None:
            raise ValueError("this loop has no compiled path (EndpointLoop.compiled is None)")
        from mami_drake.kernels.endpoint import loop_step

        MF, MI, LF, LI = self.compiled
        mem = np.array(memory, dtype=float)
        diag = np.zeros(sum(s for _, s in self.diagnostics_layout))
        out = np.zeros(self._n)
        zero = self._zeros
        law_actuation = np.asarray(law_actuation, float)
        status = loop_step(MF, MI, LF, LI, np.asarray(plant_state, dtype=float), law_actuation,
                           law_actuation if law_interval is None else np.asarray(law_interval, float), True,
                           np.asarray(desired, float), np.asarray(pose, float), float(valid),
                           zero if feedforward is None else np.asarray(feedforward, float), feedforward is not None,
                           mem, diag, out)
        if status != 0:
            raise ValueError(f"the compiled end-point sample failed (status {status})")
        return out, diag, mem

    # ------------------------------------------------------------------ layout helpers
    def diagnostics_slices(self) -> dict[str, slice]:
        return diagnostics_slices(self._n)

    def _refresh_model(self, xs, mem, scratch) -> None:
        """u_ref, phi_ref, G_ref, W and the joints' inertia diagonal at the encoders."""
        lay, m, n = self._lay, self._m, self._n
        u, G, inertia = self._kin.evaluate(xs, scratch=scratch)
        meas = self.model.measured(xs)
        k = self._driven
        if self.settings.lock_micro:
            # The micro joints held: the plate moves with the macro joints alone, through the
            # macro block of I* (the locked joints' rows and columns drop out).
            B = G[:, k] @ np.linalg.inv(inertia[np.ix_(k, k)])
        else:
            S = np.zeros((n, m))
            S[k, np.arange(m)] = 1.0
            B = G @ np.linalg.solve(inertia, S)
        mem[lay["u_ref"]] = u
        mem[lay["phi_ref"]] = meas.phi
        mem[lay["G_ref"]] = G.ravel()
        mem[lay["W"]] = np.linalg.inv(B).ravel()
        mem[lay["inertia_diag"]] = np.diag(inertia)

    def _encoder_pose(self, phi, mem) -> np.ndarray:
        lay, m, n = self._lay, self._m, self._n
        G = mem[lay["G_ref"]].reshape(m, n)
        return mem[lay["u_ref"]] + G @ (phi - mem[lay["phi_ref"]])

    # ------------------------------------------------------------------ one sample
    def received(self, law_phi, mem) -> tuple[np.ndarray, np.ndarray]:
        """(applied, total) in phi order: what the plant receives while the law's torque is
        ``law_phi`` (phi order), with the correction and feed-forward latched at the last sample
        (``mem``), clipped to the torque limits, and the sum before the clipping."""
        lay = self._lay
        total = law_phi + mem[lay["ff"]] + mem[lay["correction"]]
        return np.clip(total, -self.torque_limits, self.torque_limits), total

    def _law_phi(self, law_actuation) -> np.ndarray:
        law = np.empty(self._n)
        law[self._actuator_phi] = np.asarray(law_actuation, dtype=float)
        return law

    def _close_interval(self, law, mem) -> None:
        """The bookkeeping of the interval [t_k-1, t_k) that ends at this sample, from what the
        plant received over it: the law's torque in force over it (``law``, phi order: the law's
        output before the events of t_k) plus the correction and feed-forward latched at t_k-1.
        Its task acceleration joins the observer's ring (anti-windup), its torque the model
        period's window, and its clipping gates the harmonics' learning of t_k-1."""
        s = self.settings
        lay, m, D = self._lay, self._m, self._D
        applied, total = self.received(law, mem)
        ff = mem[lay["ff"]]
        saturated = bool(np.any(applied != total))
        if s.enabled and len(self._harm_rate):
            # Learn only from a valid reading with the torques unclipped, and not for harmonic_time
            # after either: the observer's estimate is then re-converging from the encoders'
            # fallback (its transient is not the harmonic) and the applied cancellation is not
            # the one computed.
            hold = int(round(mem[lay["harmonic_hold"]][0]))
            if mem[lay["ok"]][0] < 0.5 or saturated:
                hold = int(round(s.harmonic_time / self._h))
            elif hold > 0:
                hold -= 1
            else:
                mem[lay["harmonic"]] = mem[lay["learnt"]]
            mem[lay["harmonic_hold"]] = hold
        # Anti-windup: the observer's input is the task acceleration of what the loop really
        # added to the law's torque (the driving joints' part, through B = W^-1; W of t_k-1).
        W = mem[lay["W"]].reshape(m, m)
        added = (applied - law - ff)[self._driven]
        a_ring = mem[lay["a_ring"]].reshape(D + 1, m)
        mem[lay["a_ring"]] = np.vstack([a_ring[1:], np.linalg.solve(W, added)[None, :]]).ravel()
        # The mean applied torque over each model period (the 1 kHz law's period), complete with
        # its last interval: what the law's payload estimator regresses on.
        mem[lay["reg_tau"]] = applied - ff  # this interval's, for the payload regression (step 7)
        j = (int(round(mem[lay["count"]][0])) - 1) % s.model_every
        window = applied - ff if j == 0 else mem[lay["window_sum"]] + applied - ff
        mem[lay["window_sum"]] = window
        if j == s.model_every - 1:
            mem[lay["window_mean"]] = window / s.model_every

    def _regression_sample(self, count, ok, y, u_enc_then, phi_now, mem) -> None:
        """Step 7 at sample ``count``: the link angles the reading shows at t - L, into the open
        window; at a window's end, the regression sample of the window before (module docstring)."""
        s = self.settings
        lay, m, n, D, M = self._lay, self._m, self._n, self._D, s.model_every
        ring = mem[lay["phi_ring"]].reshape(D, n)  # a view: newest first
        p = ring[D - 1].copy() if count >= D else np.array(phi_now, dtype=float)  # phi at t - L
        ring[1:] = ring[:-1].copy()
        ring[0] = phi_now
        # The angles at t - L: the encoders' (deflection-corrected) plus, on the macro joints, what
        # the reading shows they miss, G_l^-1 (y - u_enc(t - L)) (first order).
        clean = ok and count >= D + 1  # a reading, and an interval D back (below)
        if ok:
            G = mem[lay["G_ref"]].reshape(m, n)[:, self._macro]
            r = y - u_enc_then
            try:
                p[self._macro] += np.linalg.solve(G, r) if G.shape[0] == G.shape[1] else np.linalg.lstsq(G, r)[0]
            except np.linalg.LinAlgError:  # a singular G_l: no angles from this reading
                clean = False
        # The torque of the interval D samples back (the one the reading's time closes).
        tring = mem[lay["reg_tau_ring"]].reshape(D, n)
        tau_then = tring[D - 1].copy()
        tring[1:] = tring[:-1].copy()
        tring[0] = mem[lay["reg_tau"]]
        bad = int(round(mem[lay["reg_bad"]][0]))
        if not clean:  # the window and the two after it hold this sample: not clean
            bad = 3 * M + 1
        mem[lay["reg_tsum"]] += tau_then
        if (count + 1) % M == 0:
            P_k = (mem[lay["reg_psum"]] + 0.5 * (mem[lay["reg_pstart"]] + p)) / M  # trapezoid over the window
            W_k = mem[lay["reg_tsum"]] / M
            P = mem[lay["reg_P"]].reshape(3, n)  # P_(k-1), P_(k-2), P_(k-3)
            W = mem[lay["reg_W"]].reshape(2, n)  # W_(k-1), W_(k-2)
            windows = int(round(mem[lay["reg_windows"]][0])) + 1
            valid = windows >= 4 and bad == 0
            H = M * self._h
            out = mem[lay["regression"]]  # a view
            out[:n] = (P_k - 2.0 * P[0] + P[1]) / (H * H)  # the acceleration, centred on window k-1
            out[n : 2 * n] = W[0]  # window k-1's mean torque
            out[2 * n : 3 * n] = P[0]  # window k-1's mean angles
            out[3 * n : 4 * n] = (P_k - P[1]) / (2.0 * H)  # its rate
            out[4 * n] = 1.0 if valid else 0.0
            P[1:] = P[:2].copy()
            P[0] = P_k
            W[1] = W[0]
            W[0] = W_k
            mem[lay["reg_windows"]] = windows
            mem[lay["reg_pstart"]] = p
            mem[lay["reg_psum"]] = 0.0
            mem[lay["reg_tsum"]] = 0.0
        else:
            mem[lay["reg_psum"]] += p
        mem[lay["reg_bad"]] = max(bad - 1, 0)

    def period_torque(self, law_phi, mem) -> np.ndarray:
        """The mean torque (phi order, feed-forward left out) over the model period that ends with
        the current interval when it is that period's last (the law's sample instants: the
        current interval's torque is ``law_phi`` + the latched correction, known in full), else
        over the last complete one."""
        lay, M = self._lay, self.settings.model_every
        count = int(round(mem[lay["count"]][0]))
        j_open = (count - 1) % M
        if count < 1 or j_open != M - 1:
            return mem[lay["window_mean"]].copy()
        applied, _ = self.received(law_phi, mem)
        partial = mem[lay["window_sum"]] if j_open > 0 else 0.0
        return (partial + applied - mem[lay["ff"]]) / M

    def compute(self, t, plant_state, law_actuation, desired, pose, valid, memory, *, scratch=None,
                feedforward=None, law_interval=None):
        """One sample t_k: (actuation [actuator order], diagnostics, new memory).

        ``law_actuation`` is the law's torque as the loop's input has it at t_k before that
        instant's events: the one in force over [t_k-1, t_k), which closes the last interval
        (:meth:`_close_interval`). The correction of t_k (and ``feedforward``, actuator order,
        e.g. the nominal friction, added to the law's torque; the observer and the period torque
        leave it out: it cancels what the model omits) is latched in the memory; the plant
        receives clip(the law's *current* torque + them) (:meth:`received`, the ``actuation``
        port), so a new law sample reaches it at its own instant. The returned actuation and the
        diagnostics' ``correction``, ``actuation_total`` and ``saturated`` are those of
        ``law_actuation`` held over [t_k, t_k+1) (the ports evaluate them at the law's current
        torque). ``law_interval`` (actuator order): the law's torque over [t_k-1, t_k) when it
        is not ``law_actuation`` (the system passes :meth:`_interval_input`); None: it is."""
        s = self.settings
        lay, m, n, D = self._lay, self._m, self._n, self._D
        mem = np.array(memory, dtype=float)
        xs = np.asarray(plant_state, dtype=float)
        meas = self.model.measured(xs)
        law = self._law_phi(law_actuation)
        count = int(round(mem[lay["count"]][0]))
        if count >= 1:
            self._close_interval(law if law_interval is None else self._law_phi(law_interval), mem)
        if count % s.model_every == 0:
            self._refresh_model(xs, mem, scratch)
        ff = np.zeros(n)
        if feedforward is not None:
            ff[self._actuator_phi] = np.asarray(feedforward, dtype=float)
        d = np.asarray(desired, dtype=float)
        L = self.sensor.latency
        u_d_then = d[:m] - L * d[m : 2 * m] + 0.5 * L * L * d[2 * m : 3 * m]
        # The encoder pose now, and the one of the reading's time (t - L).
        u_enc = self._encoder_pose(meas.phi, mem)
        ring = mem[lay["u_enc_ring"]].reshape(D, m)
        u_enc_then = ring[D - 1].copy() if count >= D else u_enc.copy()
        ok = bool(valid >= 0.5)
        y = np.asarray(pose, dtype=float)
        self._regression_sample(count, ok, y, u_enc_then, meas.phi, mem)
        off = mem[lay["offset"]]
        if ok:
            off = off + self._alpha * ((y - u_enc_then) - off) if count >= D else y - u_enc_then
            y_used = y
        else:
            y_used = u_enc_then + off
        if s.track == "virtual":
            # The virtual end effector: the micro joints' part of the pose taken out (G_s at the
            # model's reference, phi_s from the encoders: the micro joints are rigid).
            G_s = mem[lay["G_ref"]].reshape(m, n)[:, self._micro]
            y_used = y_used - G_s @ (meas.phi[self._micro] - self._phi0[self._micro])
        e_meas = y_used - u_d_then
        x = mem[lay["x"]].reshape(3, m)  # rows: e, e_dot, d (per axis), at t - L
        a_ring = mem[lay["a_ring"]].reshape(D + 1, m)  # oldest first: a_(k-1-D) ... a_(k-1)
        A, Bu, Lg = self._A, self._Bu, self._L
        if count == 0:
            x = np.vstack([e_meas, np.zeros(m), np.zeros(m)])
        else:
            x = A @ x + np.outer(Bu, a_ring[0])
            x = x + np.outer(Lg, e_meas - x[0])
        xp = x.copy()
        for j in range(1, D + 1):
            xp = A @ xp + np.outer(Bu, a_ring[j])
        e_hat, edot_hat, d_hat = xp[0], xp[1], xp[2]
        correction = np.zeros(n)
        W = mem[lay["W"]].reshape(m, m)
        inertia_diag = mem[lay["inertia_diag"]]
        if s.enabled:
            a_cmd = -self._kp * e_hat - self._kd * edot_hat - d_hat
            if s.command_filter:
                af = mem[lay["a_filter"]].reshape(2, m)  # starts at rest (zero)
                af[0] += self._beta * (a_cmd - af[0])
                af[1] += self._beta * (af[0] - af[1])
                mem[lay["a_filter"]] = af.ravel()
                a_cmd = af[1].copy()
            if len(self._harm_rate):
                a_h, learnt = self._cancel_harmonics(meas, e_hat, mem, first=count == 0)
                a_cmd = a_cmd + a_h
                mem[lay["learnt"]] = learnt  # kept or not when this interval closes
            correction[self._driven] = W @ a_cmd
        at_limit = 0.0
        phi_s = meas.phi[self._micro]
        phidot_s = meas.phidot[self._micro]
        if s.lock_micro and s.lock_servo:
            wl = 2.0 * math.pi * s.lock_bandwidth
            err = phi_s - self._phi0[self._micro]
            correction[self._micro] += -inertia_diag[self._micro] * (wl * wl * err + 2.0 * wl * phidot_s)
        elif s.joints == "micro" and not s.lock_micro:
            over = np.clip(phi_s, self.stroke_lower, self.stroke_upper)
            pen = phi_s - over
            if np.any(pen != 0.0):
                at_limit = 1.0
                # Past its usable stroke the loop's own push outward on a joint fades out (gone at
                # half the margin to the range) and the barrier holds it. The loop's command grows
                # with the plate's error, which grows while the stage is held, so left in it would
                # overpower any finite barrier and drive the joint out of its range (the industrial
                # stage's theta under a doubled quill friction: docs/industrial_mechanism.md).
                cm = correction[self._micro]
                margin = np.where(pen > 0.0, self._fade_upper, self._fade_lower)
                keep = 1.0 - np.clip(np.abs(pen) / margin, 0.0, 1.0)
                correction[self._micro] = np.where(cm * pen > 0.0, keep * cm, cm)
                wb = 2.0 * math.pi * s.barrier_bandwidth
                pen_rate = np.where(pen != 0.0, phidot_s, 0.0)
                correction[self._micro] += -inertia_diag[self._micro] * (wb * wb * pen + 2.0 * wb * pen_rate)
        new_enc = np.vstack([u_enc[None, :], ring[: D - 1]]) if D > 1 else u_enc[None, :]
        mem[lay["x"]] = x.ravel()
        mem[lay["u_enc_ring"]] = new_enc.ravel()
        mem[lay["offset"]] = off
        mem[lay["count"]] = count + 1
        mem[lay["u_d"]] = d[:m]
        mem[lay["correction"]] = correction
        mem[lay["ff"]] = ff
        mem[lay["ok"]] = 1.0 if ok else 0.0
        mem[lay["law_seen"]] = law
        applied, total = self.received(law, mem)
        diag = np.concatenate(
            [e_meas, e_hat, edot_hat, d_hat, applied - law - ff, applied, [at_limit], [1.0 if ok else 0.0],
             [float(np.any(applied != total))]]
        )
        return applied[self._actuator_phi], diag, mem

    def _cancel_harmonics(self, meas, e_hat, mem, first: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Step 4b: the task acceleration that cancels the known harmonics, and the coefficients
        after one step of their learning (:meth:`compute` keeps them or not). With
        ``harmonic_displacement`` it also updates psi'' (in ``mem``; ``first``: the first sample,
        whose rate starts the difference)."""
        s = self.settings
        m = self._m
        psi = self._harm_rate * meas.phi[self._harm_joint]
        rate = self._harm_rate * meas.phidot[self._harm_joint]  # d psi / dt [rad/s], signed
        w = np.abs(rate)
        f_min = s.harmonic_min_frequency
        gate = np.clip(w / (2.0 * math.pi * f_min) - 1.0, 0.0, 1.0)
        # The closed loop's response to a known task acceleration, P = 1 / (kp - w^2 + j kd w):
        # a cos(psi) input appears in e as |P| cos(psi + phi_P), phi_P signed with the rate.
        re, im = self._kp - w * w, self._kd * w
        mag = np.hypot(re, im)  # 1 / |P|
        phase = -np.sign(rate) * np.arctan2(im, re)
        coef = mem[self._lay["harmonic"]].reshape(m, len(w), 2).copy()
        c, sn = np.cos(psi), np.sin(psi)
        if s.harmonic_displacement:
            # psi'': the encoder rate's difference through two first-order sections (the last
            # rate and the filter's states in the memory; compute stores them every sample).
            hr = mem[self._lay["harmonic_rate"]].reshape(3, len(w))  # rows: last rate, section 1, 2
            prev = rate if first else hr[0]
            hr[1] += self._gamma * ((rate - prev) / self._h - hr[1])
            hr[2] += self._gamma * (hr[1] - hr[2])
            hr[0] = rate
            mem[self._lay["harmonic_rate"]] = hr.ravel()
            P, A = self._displacement_response(rate, hr[2])
            # The coefficients as a phasor C = alpha - j beta of y = Re(C e^{j psi}); the loop adds
            # Re(A C e^{j psi}), A = R (psi'^2 - j psi''): -y'' less what the observer takes out.
            q = A[None, :] * (coef[:, :, 0] - 1j * coef[:, :, 1])
            out = (q.real * c - q.imag * sn).sum(axis=1)
            # The same gradient step as below, through e's response F = P A to C.
            F = P * A
            phase = np.angle(F)
            k = gate * 2.0 * self._h / (s.harmonic_time * np.maximum(np.abs(F), 1e-300))
        else:
            out = (gate * (coef[:, :, 0] * c + coef[:, :, 1] * sn)).sum(axis=1)
            # Gradient of e^2 / 2 on each coefficient, scaled so that each converges as exp(-t / tau).
            k = gate * 2.0 * mag * self._h / s.harmonic_time
        coef[:, :, 0] -= np.outer(e_hat, k * np.cos(psi + phase))
        coef[:, :, 1] -= np.outer(e_hat, k * np.sin(psi + phase))
        return out, coef.ravel()

    def _displacement_response(self, rate, accel) -> tuple[np.ndarray, np.ndarray]:
        """(P, A = R (psi'^2 - j psi'')) per harmonic (``harmonic_displacement``): A C is the
        cancellation's phasor for a harmonic's learnt displacement phasor C, P A the plate error's
        phasor per unit of C (the learning's gradient). psi'^2 - j psi'' takes the
        displacement to the acceleration -y''; the observer, told the cancellation, already removes
        all but R of the disturbance (it acts on d, not on a known input), so the cancellation that
        leaves no error is R times the disturbance, R = N / Delta at s = j psi' (signed: R(-j w) is
        R(j w)'s conjugate, which is why coefficients taken as the cancellation itself point the
        wrong way after a velocity reversal) with, on the continuous per-axis model of step 3
        (observer poles at -omega_o: l = (3 omega_o, 3 omega_o^2, omega_o^3)),
        N = s (s^2 + (l1 + kd) s + l2 + kd l1 + kp), Delta = (s + omega_o)^3;
        P = 1 / (kp - psi'^2 + j kd psi') the closed loop's response to a known acceleration."""
        wo, kp, kd = self._wo, self._kp, self._kd
        sj = 1j * np.asarray(rate, dtype=float)
        l1, l2 = 3.0 * wo, 3.0 * wo * wo
        R = sj * (sj * sj + (l1 + kd) * sj + l2 + kd * l1 + kp) / (sj + wo) ** 3
        P = 1.0 / (kp + kd * sj + sj * sj)
        return P, R * (np.square(rate) - 1j * np.asarray(accel, dtype=float))

    def _feedforward(self, context):
        return self.feedforward_input.Eval(context) if self.feedforward_input.HasValue(context) else None

    def _inputs(self, context):
        return (
            self.state_input.Eval(context),
            self.law_actuation_input.Eval(context),
            self.desired_input.Eval(context),
            self.pose_input.Eval(context),
            float(self.valid_input.Eval(context)[0]),
        )

    def _memory(self, context) -> np.ndarray:
        return context.get_discrete_state(self._memory_state).value()

    def _calc_actuation(self, context, output) -> None:
        if self.compiled is not None:
            from mami_drake.kernels.endpoint import loop_received

            _, _, LF, LI = self.compiled
            loop_received(LF, LI, self.law_actuation_input.Eval(context), self._memory(context),
                          output.get_mutable_value())
            return
        applied, _ = self.received(self._law_phi(self.law_actuation_input.Eval(context)), self._memory(context))
        output.SetFromVector(applied[self._actuator_phi])

    def _interval_input(self, context, mem):
        """The torque before this loop (actuator order) over the current interval [t_k-1, t_k),
        unambiguous at its end: the 1 kHz and 10 kHz event times are computed apart (j T and
        k h) and at about a fifth of the law's instants k h rounds an ulp above j T, so at t_k
        the law's output may already show its next sample (received for 2e-18 s only). From
        ``law_interval`` when connected (the loop before this one's ``interval_actuation``);
        else ``law_actuation`` is the law's, which changes at its instants only: over an
        interval that starts at one (count % model_every == 0) its value now, over any other
        the value read at the interval's start."""
        if self.law_interval_input.HasValue(context):
            return self.law_interval_input.Eval(context)
        lay = self._lay
        count = int(round(mem[lay["count"]][0]))
        if count >= 1 and (count - 1) % self.settings.model_every != 0:
            return mem[lay["law_seen"]][self._actuator_phi]
        return self.law_actuation_input.Eval(context)

    def derived_interval(self, law_actuation, mem) -> np.ndarray:
        """:meth:`_interval_input` with ``law_interval`` unconnected (actuator order): the law's
        torque over the current interval, from ``law_actuation`` and the memory."""
        count = int(round(mem[self._lay["count"]][0]))
        if count >= 1 and (count - 1) % self.settings.model_every != 0:
            return mem[self._lay["law_seen"]][self._actuator_phi]
        return np.asarray(law_actuation, dtype=float)

    def _interval_law(self, context, mem) -> np.ndarray:
        return self._law_phi(self._interval_input(context, mem))

    def _compiled_outputs(self, context):
        """(actuation, interval_actuation, diagnostics, period_torque) of the compiled path."""
        from mami_drake.kernels.endpoint import loop_outputs

        _, _, LF, LI = self.compiled
        n = self._n
        has_interval = self.law_interval_input.HasValue(context)
        interval = self.law_interval_input.Eval(context) if has_interval else self._zeros
        diag = context.get_discrete_state(self._diagnostics_state).value()
        out = (np.empty(n), np.empty(n), np.empty(diag.size), np.empty(n))
        loop_outputs(LF, LI, self.law_actuation_input.Eval(context), interval, has_interval, self._memory(context),
                     diag, *out)
        return out

    def _calc_interval_actuation(self, context, output) -> None:
        if self.compiled is not None:
            output.SetFromVector(self._compiled_outputs(context)[1])
            return
        mem = self._memory(context)
        applied, _ = self.received(self._interval_law(context, mem), mem)
        output.SetFromVector(applied[self._actuator_phi])

    def _calc_diagnostics(self, context, output) -> None:
        """The last sample's diagnostics, with what the plant receives over the current interval."""
        if self.compiled is not None:
            output.SetFromVector(self._compiled_outputs(context)[2])
            return
        diag = context.get_discrete_state(self._diagnostics_state).CopyToVector()
        mem = self._memory(context)
        law = self._interval_law(context, mem)
        applied, total = self.received(law, mem)
        corr, tot, sat = self._received_slices
        diag[corr] = applied - law - mem[self._lay["ff"]]
        diag[tot] = applied
        diag[sat] = float(np.any(applied != total))
        output.SetFromVector(diag)

    def _calc_payload_regression(self, context, output) -> None:
        output.SetFromVector(self._memory(context)[self._lay["regression"]])

    def _calc_period_torque(self, context, output) -> None:
        if self.compiled is not None:
            output.SetFromVector(self._compiled_outputs(context)[3])
            return
        mem = self._memory(context)
        output.SetFromVector(self.period_torque(self._interval_law(context, mem), mem))

    def _update(self, context, discrete_state) -> None:
        if self.compiled is not None and self._compiled_update(context, discrete_state):
            return
        xs, law, d, pose, valid = self._inputs(context)
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        memory = self._memory(context)
        interval = self._interval_input(context, memory)
        _, diag, mem = self.compute(context.get_time(), xs, law, d, pose, valid, memory, scratch=scratch,
                                    feedforward=self._feedforward(context), law_interval=interval)
        discrete_state.get_mutable_vector(self._diagnostics_state).SetFromVector(diag)
        discrete_state.get_mutable_vector(self._memory_state).SetFromVector(mem)

    def _compiled_update(self, context, discrete_state) -> bool:
        """The sample on the compiled path, written into ``discrete_state`` (which holds the
        current state); False when it fails (the caller runs the reference, which decides)."""
        from mami_drake.kernels.endpoint import loop_step

        MF, MI, LF, LI = self.compiled
        zero = self._zeros
        has_interval = self.law_interval_input.HasValue(context)
        has_ff = self.feedforward_input.HasValue(context)
        status = loop_step(
            MF, MI, LF, LI, self.state_input.Eval(context), self.law_actuation_input.Eval(context),
            self.law_interval_input.Eval(context) if has_interval else zero, has_interval,
            self.desired_input.Eval(context), self.pose_input.Eval(context), float(self.valid_input.Eval(context)[0]),
            self.feedforward_input.Eval(context) if has_ff else zero, has_ff,
            discrete_state.get_mutable_value(int(self._memory_state)),
            discrete_state.get_mutable_value(int(self._diagnostics_state)), np.empty(self._n))
        return status == 0

    def _initialize(self, context, discrete_state) -> None:
        """Before the first sample nothing is latched (the plant receives the law's torque, no
        correction yet) and the model is evaluated at the initial encoders."""
        xs = self.state_input.Eval(context)
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        mem = np.zeros(self.memory_size)
        self._refresh_model(xs, mem, scratch)
        diag = np.zeros(sum(s for _, s in self.diagnostics_layout))
        diag[self.diagnostics_slices()["valid"]] = 1.0
        discrete_state.get_mutable_vector(self._diagnostics_state).SetFromVector(diag)
        discrete_state.get_mutable_vector(self._memory_state).SetFromVector(mem)
