"""The settings of the two LCM processes: the wire, the watchdogs, the safe hold, faults of the wire.

Every number the robot and control processes use lives here, in a frozen dataclass with its
default (docs/robot.md argues them). The rates are the scenario's: the status and the command at
``control.period`` (1 kHz), the 10 kHz end-point stage at its sensor's period, inside the robot
process.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

__all__ = ["DEFAULT_URL", "URL_SCHEMES", "HoldSettings", "LinkSettings", "WatchdogSettings", "WireFaults",
           "check_url", "load_lcm_config"]

DEFAULT_URL = "udpm://239.255.76.67:7667?ttl=0"
"""LCM's own default group and port with ``ttl=0``: the packets never leave this host."""

URL_SCHEMES = ("udpm", "memq")
"""The LCM providers accepted: UDP multicast (two processes, one host or a lab network) and the
in-process queue (both sides in one process: the deterministic tests)."""


def check_url(url: str) -> str:
    """``url`` when its scheme is one of :data:`URL_SCHEMES` (and a UDP one names its group and
    port); else ValueError in one line naming what is wrong."""
    if not isinstance(url, str) or "://" not in url:
        raise ValueError(f"--lcm-url {url!r} is not an LCM URL (expected e.g. {DEFAULT_URL} or memq://)")
    parts = urlsplit(url)
    if parts.scheme not in URL_SCHEMES:
        raise ValueError(f"--lcm-url {url!r}: unknown LCM provider {parts.scheme!r} (one of "
                         f"{', '.join(s + '://' for s in URL_SCHEMES)})")
    if parts.scheme == "udpm":
        try:
            port = parts.port
        except ValueError:
            port = None
        if not parts.hostname or port is None:
            raise ValueError(f"--lcm-url {url!r}: a udpm URL names its multicast group and port "
                             f"(udpm://GROUP:PORT?ttl=N, e.g. {DEFAULT_URL})")
    return url


def _positive(name: str, v) -> float:
    if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class LinkSettings:
    """Where the two processes meet: the LCM URL and the channels."""

    url: str = DEFAULT_URL
    status_channel: str = "MAMI_STATUS"
    """lcmt_iiwa_status: the encoders (q, v) and the torque applied, at the control rate."""
    endpoint_channel: str = "MAMI_ENDPOINT"
    """mami_endpoint_t: the end-point sensor's latest reading, its time stamp and validity."""
    stage_channel: str = "MAMI_STAGE"
    """mami_stage_t: what the 1 kHz law reads from the 10 kHz stage (a scenario with an end-point loop)."""
    command_channel: str = "MAMI_COMMAND"
    """lcmt_iiwa_command: the torque to apply (num_torques), or a hold (num_joints > 0: hold pose)."""

    def __post_init__(self):
        check_url(self.url)


@dataclass(frozen=True)
class WatchdogSettings:
    """The limits past which a side stops trusting the other and holds (docs/robot.md)."""

    status_timeout: float = 0.05
    """[s] of wall time without a new status after which the controller publishes the hold
    command (50 control periods: above a shared machine's scheduling stalls, far below the
    0.5 Hz motion's time scale)."""
    command_timeout: float = 0.05
    """[s] of robot time by which the command applied may be older than the robot's clock
    before the robot holds on its own."""
    start_timeout: float = 30.0
    """[s] the robot waits at its initial state for a first command (and the controller for a
    first status) before it gives up."""
    stop_after: float = 1.0
    """[s] the controller keeps publishing the hold command after its watchdog tripped, then
    writes its log and exits."""

    def __post_init__(self):
        for name in ("status_timeout", "command_timeout", "start_timeout", "stop_after"):
            _positive(f"watchdog.{name}", getattr(self, name))


@dataclass(frozen=True)
class HoldSettings:
    """The safe command: every micro actuator's torque zero, every macro joint braked at the pose
    the robot held when the hold began (a stiff joint-space spring and damper on the encoders,
    clipped to the torque limits: what a drive's brake does, simulated)."""

    stiffness: float = 2000.0
    """[N m / rad] per macro joint (the parallel mechanism's link-side inertia of about 1 kg m^2:
    a ~7 Hz hold)."""
    damping: float = 100.0
    """[N m s / rad] per macro joint (about critical at that inertia)."""

    def __post_init__(self):
        _positive("hold.stiffness", self.stiffness)
        _positive("hold.damping", self.damping)


@dataclass(frozen=True)
class WireFaults:
    """Faults of the wire, applied where a process receives (tests and benchmarks; none by default)."""

    delay: float = 0.0
    """[s] every message is held before its receiver sees it."""
    drop: float = 0.0
    """The fraction of messages lost, each independently."""
    seed: int = 0

    def __post_init__(self):
        if isinstance(self.delay, bool) or not (math.isfinite(self.delay) and self.delay >= 0):
            raise ValueError(f"wire delay must be a non-negative finite time [s], got {self.delay!r}")
        if isinstance(self.drop, bool) or not (0.0 <= self.drop < 1.0):
            raise ValueError(f"wire drop must be a fraction in [0, 1), got {self.drop!r}")

    @property
    def active(self) -> bool:
        return self.delay > 0 or self.drop > 0


CONFIG_GROUPS = {"link": LinkSettings, "watchdog": WatchdogSettings, "hold": HoldSettings}
"""The groups of an ``--lcm-config`` file, each a settings class's fields (any subset)."""


def _mutable(cls):
    """A plain dataclass with ``cls``'s fields, types and defaults (Drake's YAML loader fills
    objects in place: a frozen class cannot be its schema)."""
    hints = typing.get_type_hints(cls)
    fields = [(f.name, hints[f.name], dataclasses.field(default=f.default)) for f in dataclasses.fields(cls)]
    return dataclasses.make_dataclass(f"{cls.__name__}Config", fields)


def load_lcm_config(path: str | Path) -> dict:
    """The settings of an ``--lcm-config`` YAML file (``link:``, ``watchdog:``, ``hold:``, each a
    subset of its class's fields), read by ``yaml_load_typed``: group name -> frozen settings
    (the defaults where the file is silent). Raises ValueError naming the file and the problem."""
    from pydrake.common.yaml import yaml_load_typed

    mirrors = {name: _mutable(cls) for name, cls in CONFIG_GROUPS.items()}
    schema = dataclasses.make_dataclass("LcmConfig", [(name, m, dataclasses.field(default_factory=m))
                                                      for name, m in mirrors.items()])
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--lcm-config {path}: no such file")
    try:
        loaded = yaml_load_typed(schema=schema, filename=str(path))
    except RuntimeError as exc:
        raise ValueError(f"--lcm-config {path}: {str(exc).strip().splitlines()[0]}") from None
    return {name: cls(**dataclasses.asdict(getattr(loaded, name))) for name, cls in CONFIG_GROUPS.items()}
