"""Actuation and transmission of each actuated joint: the macro robot as it is built.

The paper's plant (Eq. 1) drives every joint by an ideal torque source through a rigid,
frictionless transmission. A real joint has a motor behind a gear. Per joint, this module
describes (each part off by default, so the default :class:`JointActuation` is the paper's
ideal actuator):

- :class:`Motor`: the rotor's inertia J_m [kg m^2, on the motor shaft] and the gear ratio
  N (motor angle theta_m = N theta). Reflected to the link side the rotor adds
  B = J_m N^2 to the joint's inertia.
- :class:`Compliance`: the gear's torsional stiffness, linear or a strain-wave gear's
  piecewise K1 / K2 / K3 curve with limit torques T1, T2 (the datasheet form), and a
  viscous damping across the gear. With it the motor side theta = theta_m / N and the link
  side phi are separate states, joined by the transmission torque
  tau_t = K(delta) + D delta_dot, delta = theta + e(theta_m) - phi.
- :class:`Friction`: Coulomb + viscous + Stribeck friction of the gear on the motor side
  (referred to the link side), regularized below a stated velocity.
- :class:`TransmissionError`: the kinematic error e(theta_m) of the gear's output angle, a sum
  of harmonics of the motor (wave generator) angle, amplitudes of a fraction of an arcminute.
- :class:`CurrentLoop`: the actuator's torque bandwidth, the current loop as a first-order
  lag tau_a' = 2 pi f_c (T_cmd - tau_a).

Every quantity is referred to the link (output) side, where the controller's torques and the
paper's equations live: a torque is the output torque (N times the motor torque), an angle
is the output angle (the motor angle divided by N), friction torques are output torques.

An :class:`Actuation` holds one :class:`JointActuation` per actuated joint in phi's order.
It is read from an ``actuation:`` section (of a mechanism description or of its own YAML
file) by :func:`actuation_from_mapping` / :func:`load_actuation`: keys are ``macro``,
``micro`` (a group) or a joint's name (which overrides its group part by part). The
datasheet defaults (a size-32 strain-wave gear at ratio 100 on an AC servo motor) are argued
in docs/macro_actuation.md and shipped as ``models/macro_strain_wave_32.actuation.yaml``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mami_drake.kernels import gear

__all__ = [
    "ARCMIN",
    "Actuation",
    "ActuationError",
    "Compliance",
    "CurrentLoop",
    "Friction",
    "JointActuation",
    "Motor",
    "TransmissionError",
    "actuation_from_mapping",
    "load_actuation",
    "strain_wave_32_path",
    "deviated_actuation",
]

ARCMIN = math.pi / (180.0 * 60.0)
"""One arcminute [rad]."""


def _elementwise(f, x) -> np.ndarray:
    """f (a scalar function) at every element of ``x``, in its shape (a 0-d array for a scalar)."""
    x = np.asarray(x, dtype=float)
    out = np.empty(x.shape)
    for i in np.ndindex(x.shape):
        out[i] = f(float(x[i]))
    return out


class ActuationError(ValueError):
    """An actuation description is malformed or has a bad value; the message names the field."""


def _number(name: str, v, *, positive: bool = False, signed: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ActuationError(f"{name} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ActuationError(f"{name} must be finite, got {v!r}")
    if positive and not v > 0:
        raise ActuationError(f"{name} must be positive, got {v!r}")
    if not (positive or signed) and v < 0:
        raise ActuationError(f"{name} must be non-negative, got {v!r}")
    return v


@dataclass(frozen=True)
class Motor:
    """The motor's rotor and the gear ratio.

    The rigid-rotor case (no :class:`Compliance`) adds B = J_m N^2 to the joint's diagonal of
    I* (Drake's JointActuator reflected inertia); with compliance, B is the motor side's own
    inertia.
    """

    rotor_inertia: float = 0.0
    """J_m [kg m^2] on the motor shaft (rotor, plus the wave generator of a strain-wave gear)."""
    gear_ratio: float = 1.0
    """N: motor turns per output turn."""

    def __post_init__(self):
        _number("motor.rotor_inertia", self.rotor_inertia)
        _number("motor.gear_ratio", self.gear_ratio, positive=True)

    @property
    def reflected_inertia(self) -> float:
        """B = J_m N^2 [kg m^2], the rotor's inertia at the output."""
        return float(self.rotor_inertia) * float(self.gear_ratio) ** 2

    @property
    def active(self) -> bool:
        return self.rotor_inertia > 0.0


@dataclass(frozen=True)
class Compliance:
    """The gear's torsional stiffness (output side) and damping.

    ``stiffness`` empty: a rigid gear (off). One value K: linear, tau = K delta. Three values
    (K1, K2, K3) with ``limit_torques`` (T1, T2): a strain-wave gear's datasheet curve,
    odd and piecewise linear in the deflection delta (the catalogue's torsion-angle formulas
    inverted): slope K1 up to T1, K2 from T1 to T2, K3 above. Hysteresis (below one arcminute
    on a size-32 gear above ratio 50) is not modelled.
    """

    stiffness: tuple[float, ...] = ()
    """() (rigid), (K,) or (K1, K2, K3) [N m/rad]."""
    limit_torques: tuple[float, ...] = ()
    """(T1, T2) [N m] of the three-slope curve; () for a linear one."""
    damping: float = 0.0
    """D [N m s/rad] of tau_t = K(delta) + D delta_dot."""

    def __post_init__(self):
        k = tuple(_number("compliance.stiffness", v, positive=True) for v in self.stiffness)
        t = tuple(_number("compliance.limit_torques", v, positive=True) for v in self.limit_torques)
        object.__setattr__(self, "stiffness", k)
        object.__setattr__(self, "limit_torques", t)
        _number("compliance.damping", self.damping)
        if len(k) not in (0, 1, 3):
            raise ActuationError(
                f"compliance.stiffness must be [] (rigid), [K] (linear) or [K1, K2, K3] (a strain-wave gear's "
                f"curve), got {len(k)} values"
            )
        if len(k) == 3 and (len(t) != 2 or not t[0] < t[1]):
            raise ActuationError(
                f"compliance.limit_torques must be [T1, T2] with T1 < T2 for a three-slope stiffness, got {list(t)}"
            )
        if len(k) != 3 and t:
            raise ActuationError("compliance.limit_torques belong to a three-slope stiffness [K1, K2, K3]")
        if not k and self.damping > 0:
            raise ActuationError("compliance.damping needs a stiffness (a rigid gear has no deflection to damp)")

    @property
    def active(self) -> bool:
        return bool(self.stiffness)

    def curve(self) -> tuple[float, float, float, float, float]:
        """(K1, K2, K3, delta1, delta2): slopes and the deflections at T1, T2 (inf for linear)."""
        if len(self.stiffness) == 1:
            k = self.stiffness[0]
            return k, k, k, math.inf, math.inf
        k1, k2, k3 = self.stiffness
        t1, t2 = self.limit_torques
        d1 = t1 / k1
        return k1, k2, k3, d1, d1 + (t2 - t1) / k2

    def torque(self, delta) -> np.ndarray:
        """The elastic torque K(delta) [N m] at deflections ``delta`` [rad]
        (:func:`mami_drake.kernels.gear.stiffness_torque`)."""
        curve = self.curve()
        return _elementwise(lambda d: gear.stiffness_torque.py_func(d, *curve), delta)

    def deflection(self, torque: float) -> float:
        """The deflection at a static transmission torque [rad] (the catalogue's formula,
        :func:`mami_drake.kernels.gear.deflection`)."""
        return gear.deflection.py_func(float(torque), *self.deflection_arguments())

    def deflection_arguments(self) -> tuple[bool, float, float, float, float, float, float, float]:
        """(linear, K1, K2, K3, T1, T2, delta1, delta2): :func:`~mami_drake.kernels.gear.deflection`'s
        arguments after the torque (T1 = T2 = inf for a linear gear)."""
        k1, k2, k3, d1, d2 = self.curve()
        t1, t2 = self.limit_torques if len(self.stiffness) == 3 else (math.inf, math.inf)
        return len(self.stiffness) == 1, k1, k2, k3, t1, t2, d1, d2


@dataclass(frozen=True)
class Friction:
    """Friction of the gear and motor, acting on the motor side's velocity v (output side).

    tau_f(v) = (F_c + (F_s - F_c) exp(-(v / v_s)^2)) tanh(v / v_reg) + b v

    The sign function of Coulomb friction is regularized by tanh with the velocity scale
    v_reg: below |v| ~ v_reg the friction torque falls linearly to zero (sticking becomes a
    slow creep). The slope at v = 0, F_s / v_reg, is the stiffest eigenvalue friction adds,
    F_s / (v_reg B) on an inertia B; docs/macro_actuation.md argues v_reg so that the
    error-controlled integrator resolves it without a step below the control period's
    fraction, and so that the creep is below the encoder's resolution.
    """

    coulomb: float = 0.0
    """F_c [N m]: the running (Coulomb) friction torque."""
    static: float | None = None
    """F_s [N m]: the breakaway (starting) torque, >= F_c; None: F_c (no Stribeck term)."""
    stribeck_velocity: float = 0.01
    """v_s [rad/s]: the Stribeck velocity over which F_s decays to F_c."""
    viscous: float = 0.0
    """b [N m s/rad]: the viscous coefficient."""
    regularization_velocity: float = 1.0e-3
    """v_reg [rad/s] of the tanh regularization."""

    def __post_init__(self):
        _number("friction.coulomb", self.coulomb)
        if self.static is not None:
            _number("friction.static", self.static)
            if self.static < self.coulomb:
                raise ActuationError(
                    f"friction.static {self.static!r} N m is below friction.coulomb {self.coulomb!r} N m "
                    "(the breakaway torque is at least the running torque)"
                )
        _number("friction.stribeck_velocity", self.stribeck_velocity, positive=True)
        _number("friction.viscous", self.viscous)
        _number("friction.regularization_velocity", self.regularization_velocity, positive=True)

    @property
    def static_torque(self) -> float:
        return float(self.coulomb if self.static is None else self.static)

    @property
    def active(self) -> bool:
        return self.coulomb > 0 or self.static_torque > 0 or self.viscous > 0

    def coefficients(self) -> tuple[float, float, float, float, float]:
        """(F_c, F_s, v_s, b, v_reg): :func:`~mami_drake.kernels.gear.friction_torque`'s arguments
        after the velocity."""
        return (float(self.coulomb), self.static_torque, float(self.stribeck_velocity), float(self.viscous),
                float(self.regularization_velocity))

    def torque(self, v) -> np.ndarray:
        """tau_f at velocities ``v`` [N m] (:func:`mami_drake.kernels.gear.friction_torque`)."""
        c = self.coefficients()
        return _elementwise(lambda x: gear.friction_torque.py_func(x, *c), v)


@dataclass(frozen=True)
class TransmissionError:
    """The gear's kinematic error of the output angle, e(theta_m) = sum a_k sin(h_k theta_m + p_k).

    theta_m is the motor (wave generator) angle; h_k is in cycles per motor revolution (a
    strain-wave gear: 2 per wave-generator turn from the two-lobed flexspline; 1 / N is once per
    output turn). The error needs a :class:`Compliance`: it displaces the gear's output
    relative to the motor, and the stiffness carries it to the link.
    """

    amplitudes: tuple[float, ...] = ()
    """a_k [rad] (0.4 arcmin = 1.16e-4 rad)."""
    harmonics: tuple[float, ...] = ()
    """h_k [cycles per motor revolution]."""
    phases: tuple[float, ...] = ()
    """p_k [rad]; () means all zero."""

    def __post_init__(self):
        a = tuple(_number("transmission_error.amplitudes", v) for v in self.amplitudes)
        h = tuple(_number("transmission_error.harmonics", v, positive=True) for v in self.harmonics)
        p = tuple(_number("transmission_error.phases", v, signed=True) for v in self.phases)
        if len(a) != len(h) or (p and len(p) != len(a)):
            raise ActuationError(
                f"transmission_error needs one harmonic (and one phase, or none) per amplitude, got "
                f"{len(a)} amplitudes, {len(h)} harmonics, {len(p)} phases"
            )
        object.__setattr__(self, "amplitudes", a)
        object.__setattr__(self, "harmonics", h)
        object.__setattr__(self, "phases", p if p else tuple(0.0 for _ in a))

    @property
    def active(self) -> bool:
        return any(v > 0 for v in self.amplitudes)

    def error(self, theta_m) -> tuple[np.ndarray, np.ndarray]:
        """(e, de/dtheta_m) at motor angles ``theta_m`` [rad]
        (:func:`mami_drake.kernels.gear.transmission_error`)."""
        row = np.array([self.amplitudes, self.harmonics, self.phases], dtype=float).reshape(3, -1)
        theta_m = np.asarray(theta_m, dtype=float)
        e, de = np.empty(theta_m.shape), np.empty(theta_m.shape)
        for i in np.ndindex(theta_m.shape):
            e[i], de[i] = gear.transmission_error.py_func(float(theta_m[i]), row)
        return e, de


@dataclass(frozen=True)
class CurrentLoop:
    """The actuator's torque bandwidth: tau_a' = 2 pi f_c (T_cmd - tau_a)."""

    bandwidth: float | None = None
    """f_c [Hz], the current (torque) loop's -3 dB bandwidth; None: an ideal torque source."""

    def __post_init__(self):
        if self.bandwidth is not None:
            _number("current_loop.bandwidth", self.bandwidth, positive=True)

    @property
    def active(self) -> bool:
        return self.bandwidth is not None

    @property
    def rate(self) -> float:
        """2 pi f_c [1/s] (0: off)."""
        return 0.0 if self.bandwidth is None else 2.0 * math.pi * float(self.bandwidth)


@dataclass(frozen=True)
class JointActuation:
    """One joint's motor, gear and drive; the default is the paper's ideal actuator."""

    motor: Motor = Motor()
    compliance: Compliance = Compliance()
    friction: Friction = Friction()
    transmission_error: TransmissionError = TransmissionError()
    current_loop: CurrentLoop = CurrentLoop()

    def __post_init__(self):
        for f, cls in (
            ("motor", Motor),
            ("compliance", Compliance),
            ("friction", Friction),
            ("transmission_error", TransmissionError),
            ("current_loop", CurrentLoop),
        ):
            if not isinstance(getattr(self, f), cls):
                raise ActuationError(f"{f} must be {cls.__name__}, got {getattr(self, f)!r}")
        if self.compliance.active and not self.motor.active:
            raise ActuationError(
                "a compliant transmission needs motor.rotor_inertia > 0 (the motor side is a state with an inertia)"
            )
        if self.transmission_error.active and not self.compliance.active:
            raise ActuationError(
                "transmission_error needs a compliance (the error displaces the gear's output against its stiffness)"
            )

    @property
    def ideal(self) -> bool:
        """Whether this is the paper's ideal actuator (every part off)."""
        return not (
            self.motor.active
            or self.compliance.active
            or self.friction.active
            or self.transmission_error.active
            or self.current_loop.active
        )

    @property
    def compliant(self) -> bool:
        return self.compliance.active


@dataclass(frozen=True)
class Actuation:
    """Every actuated joint's :class:`JointActuation`, in phi's order (the mechanism's)."""

    joints: tuple[JointActuation, ...] = ()
    names: tuple[str, ...] = ()
    """The joints' names, phi's order (for messages)."""
    source: str = ""
    """Where it was read from (for messages and logs)."""

    def __post_init__(self):
        if self.names and len(self.names) != len(self.joints):
            raise ActuationError(f"{len(self.names)} names for {len(self.joints)} joints")

    @classmethod
    def ideal_for(cls, model) -> Actuation:
        """The paper's ideal actuators on every joint of ``model``."""
        return cls(tuple(JointActuation() for _ in range(model.n_phi)), tuple(model.actuator_names), "ideal")

    @property
    def ideal(self) -> bool:
        return all(j.ideal for j in self.joints)

    @property
    def compliant_joints(self) -> tuple[int, ...]:
        """phi indices of the joints with a compliant transmission (each adds 2 states)."""
        return tuple(i for i, j in enumerate(self.joints) if j.compliant)

    @property
    def current_loop_joints(self) -> tuple[int, ...]:
        """phi indices of the joints with a current loop (each adds 1 state)."""
        return tuple(i for i, j in enumerate(self.joints) if j.current_loop.active)

    def replace_parts(self, indices=None, **parts) -> Actuation:
        """A copy with parts replaced (``friction=Friction(...)``) on the joints ``indices`` (all)."""
        idx = range(len(self.joints)) if indices is None else set(indices)
        joints = tuple(
            dataclasses.replace(j, **parts) if i in idx else j for i, j in enumerate(self.joints)
        )
        return dataclasses.replace(self, joints=joints)

    def without(self, *part_names: str) -> Actuation:
        """A copy with the named parts (``"friction"``, ...) back to ideal on every joint."""
        defaults = {f.name: f.default for f in dataclasses.fields(JointActuation)}
        return self.replace_parts(None, **{p: defaults[p] for p in part_names})


_PARTS = {f.name: f.type for f in dataclasses.fields(JointActuation)}
_PART_CLASSES = {
    "motor": Motor,
    "compliance": Compliance,
    "friction": Friction,
    "transmission_error": TransmissionError,
    "current_loop": CurrentLoop,
}
GROUPS = ("macro", "micro")


def _part(where: str, part: str, raw):
    cls = _PART_CLASSES[part]
    if not isinstance(raw, dict):
        raise ActuationError(f"{where}.{part} must be a mapping of {[f.name for f in dataclasses.fields(cls)]}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - names)
    if unknown:
        raise ActuationError(f"{where}.{part}: unknown field {unknown[0]!r} (the fields are {sorted(names)})")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()}
    try:
        return cls(**values)
    except ActuationError as exc:
        raise ActuationError(f"{where}: {exc}") from None
    except TypeError as exc:
        raise ActuationError(f"{where}.{part}: {exc}") from None


def actuation_from_mapping(raw, model, *, source: str = "actuation") -> Actuation:
    """An :class:`Actuation` for ``model`` from an ``actuation:`` mapping.

    Keys: ``macro`` / ``micro`` (every joint of the group) or a joint's name (from
    ``model.actuator_names``; its parts override the group's part by part). Each value maps
    part names (motor, compliance, friction, transmission_error, current_loop) to their fields.

    Raises:
        ActuationError: an unknown key, part or field, or a bad value (naming ``source``).
    """
    if raw is None:
        return dataclasses.replace(Actuation.ideal_for(model), source=source)
    if not isinstance(raw, dict):
        raise ActuationError(f"{source}: the actuation section must be a mapping, got {type(raw).__name__}")
    names = tuple(model.actuator_names)
    for key in raw:
        if key not in GROUPS and key not in names:
            raise ActuationError(
                f"{source}: unknown joint or group {key!r} (groups {list(GROUPS)}, joints {list(names)})"
            )
    joints = []
    for i, name in enumerate(names):
        group = "macro" if i < model.n_macro else "micro"
        parts = {}
        for key in (group, name):
            entry = raw.get(key)
            if entry is None:
                continue
            if not isinstance(entry, dict):
                raise ActuationError(f"{source}.{key} must be a mapping of parts {list(_PARTS)}")
            for part, value in entry.items():
                if part not in _PARTS:
                    raise ActuationError(f"{source}.{key}: unknown part {part!r} (the parts are {list(_PARTS)})")
                parts[part] = _part(f"{source}.{key}", part, value)
        try:
            joints.append(JointActuation(**parts))
        except ActuationError as exc:
            raise ActuationError(f"{source}: joint {name!r}: {exc}") from None
    return Actuation(tuple(joints), names, source)


def load_actuation(path, model) -> Actuation:
    """The ``actuation:`` section of the YAML file at ``path`` (a mechanism description or an
    actuation file) for ``model``; a file without the section gives the ideal actuators.

    Raises:
        ActuationError: a missing or malformed file, or a bad section (naming the file).
    """
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ActuationError(f"{path}: actuation file not found")
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ActuationError(f"{path}: cannot read the actuation: {exc}") from exc
    if not isinstance(raw, dict):
        raise ActuationError(f"{path}: the top level must be a mapping with an 'actuation' section")
    return actuation_from_mapping(raw.get("actuation"), model, source=str(path))


def deviated_actuation(actuation: Actuation, *, stiffness: float = 1.0, friction: float = 1.0,
                       transmission_error: float = 1.0, transmission_error_phase: float = 0.0) -> Actuation:
    """``actuation`` off its datasheet (a scenario's ``plant.deviation``, a compensation's model
    error): every compliance ``stiffness`` times stiffer (slopes and limit torques scaled: the same
    deflection breakpoints), every friction torque ``friction`` times larger, every
    transmission-error amplitude ``transmission_error`` times larger and its phases shifted by
    ``transmission_error_phase`` [rad]. The same object when nothing changes."""
    if (stiffness, friction, transmission_error, transmission_error_phase) == (1.0, 1.0, 1.0, 0.0):
        return actuation
    joints = []
    for j in actuation.joints:
        c, f, te = j.compliance, j.friction, j.transmission_error
        if c.active and stiffness != 1.0:
            c = dataclasses.replace(c, stiffness=tuple(stiffness * k for k in c.stiffness),
                                    limit_torques=tuple(stiffness * t for t in c.limit_torques))
        if f.active and friction != 1.0:
            f = dataclasses.replace(f, coulomb=friction * f.coulomb,
                                    static=None if f.static is None else friction * f.static,
                                    viscous=friction * f.viscous)
        if te.active and (transmission_error != 1.0 or transmission_error_phase != 0.0):
            phases = te.phases if len(te.phases) else (0.0,) * len(te.amplitudes)
            te = dataclasses.replace(te, amplitudes=tuple(transmission_error * a for a in te.amplitudes),
                                     phases=tuple(p + transmission_error_phase for p in phases))
        joints.append(dataclasses.replace(j, compliance=c, friction=f, transmission_error=te))
    return dataclasses.replace(actuation, joints=tuple(joints))


def strain_wave_32_path() -> Path:
    """The shipped datasheet defaults: every macro joint on a size-32 strain-wave gear at ratio
    100 driven by an AC servo motor (docs/macro_actuation.md)."""
    from mami_drake.resources import models_dir

    return models_dir() / "macro_strain_wave_32.actuation.yaml"


# The flat per-joint parameter table the plant's compiled derivative reads (one row per phi
# joint); built once per plant.
PARAM_FIELDS = (
    "B",  # reflected rotor inertia J_m N^2 [kg m^2]
    "N",  # gear ratio
    "compliant",  # 1: a compliant transmission (motor side separate), 0: rigid
    "K1", "K2", "K3", "d1", "d2",  # stiffness curve (d1, d2: deflections at T1, T2; inf: linear)
    "D",  # damping [N m s/rad]
    "Fc", "Fs", "vs", "b", "vreg",  # friction
    "rate",  # current loop 2 pi f_c [1/s] (0: off)
)
P = {name: i for i, name in enumerate(PARAM_FIELDS)}


@dataclass(frozen=True)
class ActuationTables:
    """:class:`Actuation` as arrays (the compiled derivative's parameters)."""

    params: np.ndarray = field(repr=False)
    """(n_phi, len(PARAM_FIELDS))."""
    te: np.ndarray = field(repr=False)
    """(n_phi, 3, n_harmonics): amplitudes, harmonics, phases of each joint's error (zero-padded)."""
    compliant_index: np.ndarray = field(repr=False)
    """(n_phi,) int: the joint's index among the compliant ones, -1 if rigid."""
    loop_index: np.ndarray = field(repr=False)
    """(n_phi,) int: the joint's index among those with a current loop, -1 if none."""


def actuation_tables(actuation: Actuation) -> ActuationTables:
    n = len(actuation.joints)
    params = np.zeros((n, len(PARAM_FIELDS)))
    h = max([len(j.transmission_error.amplitudes) for j in actuation.joints] + [1])
    te = np.zeros((n, 3, h))
    ci = np.full(n, -1, dtype=np.int64)
    li = np.full(n, -1, dtype=np.int64)
    nc = nl = 0
    for i, j in enumerate(actuation.joints):
        p = params[i]
        p[P["B"]] = j.motor.reflected_inertia
        p[P["N"]] = j.motor.gear_ratio
        if j.compliant:
            p[P["compliant"]] = 1.0
            p[[P["K1"], P["K2"], P["K3"], P["d1"], P["d2"]]] = j.compliance.curve()
            p[P["D"]] = j.compliance.damping
            ci[i] = nc
            nc += 1
        p[P["Fc"]] = j.friction.coulomb
        p[P["Fs"]] = j.friction.static_torque
        p[P["vs"]] = j.friction.stribeck_velocity
        p[P["b"]] = j.friction.viscous
        p[P["vreg"]] = j.friction.regularization_velocity
        p[P["rate"]] = j.current_loop.rate
        if j.current_loop.active:
            li[i] = nl
            nl += 1
        k = len(j.transmission_error.amplitudes)
        te[i, 0, :k] = j.transmission_error.amplitudes
        te[i, 1, :k] = j.transmission_error.harmonics
        te[i, 2, :k] = j.transmission_error.phases
    return ActuationTables(params, te, ci, li)
