"""The joint encoders a real controller reads: quantized, noisy angles and an estimated velocity.

With :class:`Sensors` active, the sampled controller no longer reads the plant's actuated
angles and rates: it reads phi_m = quantize(phi + noise) (the noise from a seeded Drake
``RandomSource``, one sample per control period) and, for the velocity, either the plant's
(``velocity="plant"``: a separate velocity sensor), the finite difference of phi_m over the
control period (``"difference"``: the rate at the middle of the period, so half a period
late), the second-order backward difference (3 phi_k - 4 phi_(k-1) + phi_(k-2)) / (2 h)
(``"difference2"``: no lag to first order, more noise), or the first difference low-passed with
a first-order filter (``"filtered"``, time constant ``filter_time``), or the model-based observer of
:mod:`mami_drake.control.observer` (``"observer"``: an extended Kalman filter of the angles, the
rates and the payload, predicting with the controller's model under the torque the plant
received; it also gives the adaptive law its payload estimate). The passive coordinates of the plant state
only warm-start the closure solve (Newton converges from them to the closure at phi_m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mami_drake.control.observer import ObserverSettings, observer_memory_size
from mami_drake.kernels.jit import njit

__all__ = ["Sensors", "VELOCITY_ESTIMATES", "SENSOR_MODES", "measure", "measure_kernel", "quantize"]

VELOCITY_ESTIMATES = ("plant", "difference", "difference2", "filtered", "observer")
ENCODER_SIDES = ("motor", "link")

# The kernels' sensor modes (0: sensors off).
SENSOR_TRUE_VELOCITY, SENSOR_DIFFERENCE, SENSOR_FILTERED, SENSOR_DIFFERENCE2, SENSOR_OBSERVER = 1, 2, 3, 4, 5
SENSOR_MODES = {"plant": SENSOR_TRUE_VELOCITY, "difference": SENSOR_DIFFERENCE, "difference2": SENSOR_DIFFERENCE2,
                "filtered": SENSOR_FILTERED, "observer": SENSOR_OBSERVER}
"""Sensors.velocity -> the kernels' mode."""
# The sensors' constants (Sensors.constants): SF[SF_QUANTUM] [rad] (0: none), the filter's
# coefficient, the control period; the memory: [seen, phi_prev (n), phi_prev2 (n), velocity (n)].
SF_QUANTUM, SF_FILTER, SF_PERIOD = 0, 1, 2
N_SF = 3


@njit(cache=True)
def quantize(phi, noise, quantum):
    """phi_m: the angles plus the noise, rounded to whole counts of ``quantum`` (0: none)."""
    phi_m = phi + noise
    if quantum > 0.0:
        for i in range(phi_m.size):
            phi_m[i] = np.round(phi_m[i] / quantum) * quantum
    return phi_m


@njit(cache=True)
def measure_kernel(SF, mode, memory, phi, phidot, noise):
    """The encoders: (phi_m, phidot_m, new sensor memory) (see :func:`measure`)."""
    n = phi.size
    quantum, a, h = SF[SF_QUANTUM], SF[SF_FILTER], SF[SF_PERIOD]
    phi_m = quantize(phi, noise, quantum)
    seen = memory[0]
    prev = memory[1 : 1 + n]
    prev2 = memory[1 + n : 1 + 2 * n]
    velocity = memory[1 + 2 * n : 1 + 3 * n]
    if mode == SENSOR_TRUE_VELOCITY:
        phidot_m = phidot.copy()
    elif seen < 0.5:
        phidot_m = np.zeros(n)
    else:
        diff = (phi_m - prev) / h
        if mode == SENSOR_DIFFERENCE or (mode == SENSOR_DIFFERENCE2 and seen < 1.5):
            phidot_m = diff
        elif mode == SENSOR_DIFFERENCE2:
            phidot_m = (3.0 * phi_m - 4.0 * prev + prev2) / (2.0 * h)
        else:
            phidot_m = a * velocity + (1.0 - a) * diff
    sensor = np.empty(1 + 3 * n)
    sensor[0] = min(seen + 1.0, 2.0)
    sensor[1 : 1 + n] = phi_m
    sensor[1 + n : 1 + 2 * n] = prev
    sensor[1 + 2 * n :] = phidot_m
    return phi_m, phidot_m, sensor


@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class Sensors:
    """The encoders of every actuated joint (the defaults: perfect sensors)."""

    counts_per_revolution: int | None = None
    """Encoder resolution (e.g. 2**20); None: no quantization."""
    noise: float = 0.0
    """Standard deviation of the angle noise [rad] (Gaussian, seeded by the scenario's seed)."""
    velocity: str = "plant"
    """"plant" (the plant's rates), "difference", "difference2", "filtered" (of the measured angles)
    or "observer" (the model-based observer)."""
    filter_time: float = 0.002
    """Time constant of the "filtered" estimate's first-order low-pass [s]."""
    observer: ObserverSettings = field(default_factory=ObserverSettings)
    """The "observer"'s settings."""
    encoders: str = "motor"
    """Where the encoders of a joint with a compliant transmission sit (plants/actuated.py):
    "motor" (on the motor shaft, the controller reads theta_m / N: the gear's deflection and its
    transmission error are invisible) or "link" (after the gear). Rigid joints: the same."""

    def __post_init__(self):
        c = self.counts_per_revolution
        if c is not None and (isinstance(c, bool) or not isinstance(c, int) or c < 1):
            raise ValueError(f"sensors.counts_per_revolution must be a positive integer or null, got {c!r}")
        v = self.noise
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"sensors.noise must be a non-negative finite angle [rad], got {v!r}")
        if self.velocity not in VELOCITY_ESTIMATES:
            raise ValueError(f"sensors.velocity must be one of {VELOCITY_ESTIMATES}, got {self.velocity!r}")
        f = self.filter_time
        if isinstance(f, bool) or not (isinstance(f, (int, float)) and math.isfinite(f) and f > 0):
            raise ValueError(f"sensors.filter_time must be a positive finite time [s], got {f!r}")
        if self.encoders not in ENCODER_SIDES:
            raise ValueError(f"sensors.encoders must be one of {ENCODER_SIDES}, got {self.encoders!r}")
        if not isinstance(self.observer, ObserverSettings):
            raise ValueError(f"sensors.observer must be observer settings, got {self.observer!r}")

    @property
    def active(self) -> bool:
        """Whether the controller reads anything but the plant's own state."""
        return self.counts_per_revolution is not None or self.noise > 0 or self.velocity != "plant"

    @property
    def quantum(self) -> float:
        """One encoder count [rad] (0: none)."""
        c = self.counts_per_revolution
        return 0.0 if c is None else 2.0 * math.pi / c

    def angles(self, phi, noise) -> np.ndarray:
        """phi_m: the angles plus the noise, rounded to whole counts (:func:`quantize`)."""
        return quantize(np.ascontiguousarray(phi, dtype=float), np.ascontiguousarray(noise, dtype=float),
                        self.quantum)

    def constants(self, period: float) -> np.ndarray:
        """SF: what :func:`measure_kernel` reads (``SF_*`` order)."""
        SF = np.zeros(N_SF)
        SF[SF_QUANTUM], SF[SF_FILTER], SF[SF_PERIOD] = self.quantum, self.filter_coefficient(period), period
        return SF

    def filter_coefficient(self, period: float) -> float:
        """a = exp(-period / filter_time) of v_k = a v_(k-1) + (1 - a) difference_k."""
        return math.exp(-period / self.filter_time)

    def memory_size(self, n: int) -> int:
        """The sensor memory's size: [samples seen (up to 2), phi_prev (n), phi_prev2 (n), velocity (n)],
        or the observer's (:func:`~mami_drake.control.observer.observer_memory_size`)."""
        return observer_memory_size(n) if self.velocity == "observer" else 1 + 3 * n


def measure(sensors: Sensors, period: float, memory: np.ndarray, phi, phidot, noise):
    """(phi_m, phidot_m, new sensor memory) for one sample (:func:`measure_kernel`).

    ``memory`` is the sensor memory ([seen, phi_prev, phi_prev2, velocity]); at the first
    sample the difference estimates are zero, at the second "difference2" is the first
    difference."""
    f = np.ascontiguousarray
    return measure_kernel(sensors.constants(period), SENSOR_MODES[sensors.velocity], f(memory, dtype=float),
                          f(phi, dtype=float), f(phidot, dtype=float), f(noise, dtype=float))
