"""A mechanism description: what a model file cannot say about a macro-micro mechanism.

:func:`load_mechanism_description` reads and checks the YAML file (the schema is in
:mod:`mami_drake.mechanisms.generic`'s docstring); :class:`MechanismDescription` is the
checked result. Only the checks that need no model are made here; those that need the
parsed model are made by :class:`~mami_drake.mechanisms.generic.DrakeMechanism`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, make_dataclass
from dataclasses import field as dc_field
from pathlib import Path

import yaml
from pydrake.common.yaml import yaml_load_typed

from mami_drake.mechanisms.base import PLANAR_TASK_DIM, MechanismError

__all__ = ["MODEL_TYPES", "TASK_DIM", "JointSpring", "MechanismDescription",
           "load_mechanism_description"]

TASK_DIM = PLANAR_TASK_DIM
"""The task is planar: u = (x, y, theta)."""

_FIELDS = (
    "name",
    "model",
    "macro_joints",
    "micro_joints",
    "micro_nominal",
    "end_effector_frame",
    "payload_body",
)
_OPTIONAL_FIELDS = ("joint_springs", "actuation")
"""Optional fields; ``actuation`` (each joint's motor, gear and drive) is read by
:func:`mami_drake.plants.transmission.load_actuation` from the same file. A description holds
the mechanism only: how a study runs it (its actuation file, its loops) is a scenario's
(``models/scenarios/<mechanism>_macro_micro.yaml``)."""
_MOVED_FIELDS = {
    "study_actuation": "plant.actuation",
    "study_loops": "endpoint.loop / endpoint.centering",
}
"""Fields of the previous release's descriptions -> where a scenario holds them now."""
"""Fields a description may leave out (the rest are required)."""
_SPRING_KEYS = ("stiffness", "damping", "nominal")
MODEL_TYPES = {".sdf": "sdf", ".urdf": "urdf"}

# --------------------------------------------------------------------------- description
# The YAML schema read by ``yaml_load_typed``: every field optional here (a missing one
# is reported by name after the load). Made with make_dataclass so that its field types
# are real types, not the strings ``from __future__ import annotations`` would leave.
_DescriptionSchema = make_dataclass(
    "_DescriptionSchema",
    [
        ("name", str | None, dc_field(default=None)),
        ("model", str | None, dc_field(default=None)),
        ("macro_joints", list[str] | None, dc_field(default=None)),
        ("micro_joints", list[str] | None, dc_field(default=None)),
        ("micro_nominal", list[float] | None, dc_field(default=None)),
        ("end_effector_frame", str | None, dc_field(default=None)),
        ("payload_body", str | None, dc_field(default=None)),
    ],
)


@dataclass(frozen=True)
class JointSpring:
    """A joint's own stiffness and damping about a nominal position (e.g. a flexure's guidance).

    The generalized force on the joint is tau = -stiffness (q - nominal) - damping qdot:
    N/m and N s/m on a prismatic joint, N m/rad and N m s/rad on a revolute one. On the SAP
    plant it is Drake's ``PrismaticSpring`` / ``RevoluteSpring`` with the joint's damping;
    in the mechanism's reduced dynamics it is part of N (Eq. 1).

    Attributes:
        joint: the joint's name in the model.
        stiffness: k >= 0.
        damping: d >= 0.
        nominal: q at which the spring is relaxed [m or rad]; None: the joint's position in
            phi0 (micro_nominal for a micro joint, the model's default for any other).
    """

    joint: str
    stiffness: float
    damping: float = 0.0
    nominal: float | None = None


@dataclass(frozen=True)
class MechanismDescription:
    """What a model file cannot say about a macro-micro mechanism.

    Attributes:
        name: a short name.
        model: the model file (SDF or URDF), an absolute path.
        macro_joints: the large actuated joints, in phi_l's order.
        micro_joints: the small actuated joints, in phi_s's order.
        micro_nominal: phi_s0 [rad], one per micro joint.
        end_effector_frame: the frame whose (x, y, yaw) is the task coordinate u.
        payload_body: the body whose mass is the payload mass m.
        source: the YAML file it was read from (None when built in code); error messages
            name it.
        joint_springs: joint stiffness and damping (optional field ``joint_springs``: a
            mapping joint name -> {stiffness, damping, nominal}), in the file's order.
    """

    name: str
    model: Path
    macro_joints: tuple[str, ...]
    micro_joints: tuple[str, ...]
    micro_nominal: tuple[float, ...]
    end_effector_frame: str
    payload_body: str
    source: Path | None = None
    joint_springs: tuple[JointSpring, ...] = ()

    @property
    def n_macro(self) -> int:
        return len(self.macro_joints)

    @property
    def n_micro(self) -> int:
        return len(self.micro_joints)

    @property
    def where(self) -> str:
        """The file an error message names: the YAML file, else the model file."""
        return str(self.source if self.source is not None else self.model)

    def error(self, field: str, reason: str) -> MechanismError:
        """A MechanismError naming this description's file, ``field`` and ``reason``."""
        return MechanismError(f"{self.where}: field '{field}': {reason}")


def _field_error(path: Path, field: str, reason: str) -> MechanismError:
    return MechanismError(f"{path}: field '{field}': {reason}")


def _check_name_list(path: Path, raw: dict, field: str) -> tuple[str, ...]:
    value = raw[field]
    if not isinstance(value, list) or not value:
        raise _field_error(path, field, f"must be a non-empty list of joint names, got {value!r}")
    for item in value:
        if not isinstance(item, str) or not item.strip():
            raise _field_error(path, field, f"every entry must be a joint name, got {item!r}")
    if len(set(value)) != len(value):
        dup = sorted({v for v in value if value.count(v) > 1})
        raise _field_error(path, field, f"joint(s) {dup} listed more than once")
    return tuple(value)


def _check_name(path: Path, raw: dict, field: str) -> str:
    value = raw[field]
    if not isinstance(value, str) or not value.strip():
        raise _field_error(path, field, f"must be a non-empty string, got {value!r}")
    return value.strip()


def _check_springs(path: Path, value) -> tuple[JointSpring, ...]:
    """The optional ``joint_springs`` mapping: joint name -> {stiffness, damping, nominal}."""
    field = "joint_springs"
    if value is None:
        return ()
    if not isinstance(value, dict) or not value:
        raise _field_error(
            path, field, f"must be a mapping joint name -> {{stiffness, damping, nominal}}, got {value!r}"
        )
    out = []
    for joint, entry in value.items():
        where = f"{field}: {joint}"
        if not isinstance(joint, str) or not joint.strip():
            raise _field_error(path, field, f"every key must be a joint name, got {joint!r}")
        if not isinstance(entry, dict):
            raise _field_error(path, where, f"must be a mapping with {list(_SPRING_KEYS)}, got {entry!r}")
        bad = [k for k in entry if k not in _SPRING_KEYS]
        if bad:
            raise _field_error(path, where, f"unknown key '{bad[0]}' (the keys are {list(_SPRING_KEYS)})")
        if "stiffness" not in entry:
            raise _field_error(path, where, "missing 'stiffness'")
        numbers = {}
        for key in _SPRING_KEYS:
            x = entry.get(key)
            if x is None and key != "stiffness":
                continue
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                hint = ""
                if isinstance(x, str) and re.fullmatch(r"[-+]?[0-9.]+e[0-9]+", x.strip()):
                    hint = " (YAML reads an exponent without a sign as text: write e.g. 6.0e+4)"
                raise _field_error(path, where, f"'{key}' must be a finite number, got {x!r}{hint}")
            if key != "nominal" and x < 0:
                raise _field_error(path, where, f"'{key}' must be >= 0, got {x!r}")
            numbers[key] = float(x)
        out.append(
            JointSpring(joint.strip(), numbers["stiffness"], numbers.get("damping", 0.0), numbers.get("nominal"))
        )
    return tuple(out)


def load_mechanism_description(path) -> MechanismDescription:
    """Reads and checks a mechanism description YAML file (see the generic module's docstring).

    The checks that need only the file are made here: the YAML is well formed, has the
    seven required fields with the right types (and, optionally, ``joint_springs``),
    micro_nominal has one finite position per micro joint, no joint is listed twice,
    exactly ``TASK_DIM`` = 3 macro and 3 micro joints are listed (the task is planar, and
    G_l, G_s and G~ must be square), and the model file exists and is an SDF or URDF. The
    checks that need the model (each listed joint a 1-dof revolute or prismatic joint with
    an actuator, the loops closing at phi0, ...) are made by :class:`DrakeMechanism`.

    Raises:
        MechanismError: naming the file, the field and the reason.
    """
    path = Path(path)
    if not path.is_file():
        raise MechanismError(f"{path}: mechanism description file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MechanismError(f"{path}: cannot read the mechanism description: {exc}") from exc
    # A first, untyped pass gives messages naming the field; yaml_load_typed then loads
    # the checked text against the schema.
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise MechanismError(f"{path}: malformed YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise MechanismError(
            f"{path}: malformed mechanism description: the top level must be a mapping with the "
            f"fields {list(_FIELDS)}, got {type(raw).__name__}"
        )
    moved = [k for k in raw if k in _MOVED_FIELDS]
    if moved:
        raise _field_error(path, moved[0], "a mechanism description no longer holds study settings: write it in "
                           f"a scenario's {_MOVED_FIELDS[moved[0]]} (models/scenarios/*_macro_micro.yaml)")
    unknown = [k for k in raw if k not in _FIELDS + _OPTIONAL_FIELDS]
    if unknown:
        raise _field_error(
            path,
            str(unknown[0]),
            f"unknown field (the fields are {list(_FIELDS)}, optionally {list(_OPTIONAL_FIELDS)})",
        )
    for field in _FIELDS:
        if field not in raw or raw[field] is None:
            raise _field_error(path, field, "missing")
    name = _check_name(path, raw, "name")
    model = _check_name(path, raw, "model")
    macro = _check_name_list(path, raw, "macro_joints")
    micro = _check_name_list(path, raw, "micro_joints")
    both = sorted(set(macro) & set(micro))
    if both:
        raise _field_error(path, "micro_joints", f"joint(s) {both} are also listed in macro_joints")
    nominal = raw["micro_nominal"]
    if not isinstance(nominal, list) or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in nominal
    ):
        raise _field_error(
            path,
            "micro_nominal",
            f"must be a list of finite positions [rad, or m for a prismatic joint], got {nominal!r}",
        )
    if len(nominal) != len(micro):
        raise _field_error(
            path,
            "micro_nominal",
            f"has {len(nominal)} entries but micro_joints lists {len(micro)} joints",
        )
    ee = _check_name(path, raw, "end_effector_frame")
    payload = _check_name(path, raw, "payload_body")
    try:
        typed = yaml_load_typed(schema=_DescriptionSchema, data=yaml.safe_dump({k: raw[k] for k in _FIELDS}))
    except Exception as exc:  # the untyped pass should have caught it; name the file anyway
        raise MechanismError(f"{path}: malformed mechanism description: {exc}") from exc
    if len(macro) != TASK_DIM or len(micro) != TASK_DIM:
        raise _field_error(
            path,
            "macro_joints, micro_joints",
            f"lists {len(macro)} macro and {len(micro)} micro joints, but a mechanism must have exactly "
            f"{TASK_DIM} macro and {TASK_DIM} micro joints (n_macro = n_micro = task_dim = {TASK_DIM}: the "
            "task is planar, u = (x, y, theta), and G_l, G_s and G~ must be square), each a 1-dof revolute "
            "or prismatic joint with an actuator",
        )
    springs = _check_springs(path, raw.get("joint_springs"))
    model_path = (path.parent / model).resolve()
    if not model_path.is_file():
        raise _field_error(path, "model", f"model file not found: {model_path}")
    if model_path.suffix.lower() not in MODEL_TYPES:
        raise _field_error(path, "model", f"must be an .sdf or .urdf file, got {model_path.name}")
    return MechanismDescription(
        name=name,
        model=model_path,
        macro_joints=tuple(typed.macro_joints),
        micro_joints=tuple(typed.micro_joints),
        micro_nominal=tuple(float(x) for x in typed.micro_nominal),
        end_effector_frame=ee,
        payload_body=payload,
        source=path.resolve(),
        joint_springs=springs,
    )

