"""The gear's one model (mami_drake/kernels/gear.py): compiled against interpreted, against an
independent NumPy statement of each formula, and the datasheet classes through it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mami_drake.kernels import compiled as K
from mami_drake.kernels import gear
from mami_drake.plants.transmission import Compliance, Friction, TransmissionError

# A strain-wave gear's three-slope curve (the shipped size-32 file's order of magnitude).
CURVE = Compliance(stiffness=(6.7e4, 1.1e5, 1.2e5), limit_torques=(29.0, 108.0), damping=2.0)
LINEAR = Compliance(stiffness=(5.0e4,))
FRICTION = Friction(coulomb=2.0, static=3.1, stribeck_velocity=0.02, viscous=0.4, regularization_velocity=1e-3)
TE = TransmissionError(amplitudes=(1.2e-4, 3e-5), harmonics=(2.0, 4.0), phases=(0.3, -1.1))


def _numpy_friction(v, f: Friction):
    """tau_f(v) = (F_c + (F_s - F_c) exp(-(v / v_s)^2)) tanh(v / v_reg) + b v, typed anew."""
    v = np.asarray(v, dtype=float)
    return ((f.coulomb + (f.static_torque - f.coulomb) * np.exp(-np.square(v / f.stribeck_velocity)))
            * np.tanh(v / f.regularization_velocity) + f.viscous * v)


def _numpy_stiffness(delta, c: Compliance):
    """The odd piecewise-linear K(delta) from the datasheet's slopes and limit torques, typed anew:
    the torque is continuous at T1 and T2 and its slope is K1, K2, K3 between them."""
    delta = np.asarray(delta, dtype=float)
    if len(c.stiffness) == 1:
        return c.stiffness[0] * delta
    (k1, k2, k3), (t1, t2) = c.stiffness, c.limit_torques
    d1, d2 = t1 / k1, t1 / k1 + (t2 - t1) / k2
    a = np.abs(delta)
    mag = np.piecewise(a, [a <= d1, (a > d1) & (a <= d2), a > d2],
                       [lambda x: k1 * x, lambda x: t1 + k2 * (x - d1), lambda x: t2 + k3 * (x - d2)])
    return np.sign(delta) * mag


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(20261225)


def test_friction_compiled_interpreted_and_typed_anew_agree(rng):
    v = np.concatenate([rng.normal(scale=0.05, size=200), [0.0, 1e-4, -1e-4, 2.0]])
    c = FRICTION.coefficients()
    compiled = np.array([gear.friction_torque(x, *c) for x in v])
    # One text: compiled against interpreted to rounding (exp and tanh may differ in the last bit).
    np.testing.assert_allclose(compiled, [gear.friction_torque.py_func(x, *c) for x in v], rtol=1e-12, atol=1e-15)
    # An independent statement; NumPy's exp/tanh against libm: rounding, ~1e-15 of F_s.
    np.testing.assert_allclose(FRICTION.torque(v), _numpy_friction(v, FRICTION), rtol=1e-12, atol=1e-14)
    assert FRICTION.torque(0.3).shape == ()


def test_friction_is_odd_breaks_away_and_runs_at_coulomb():
    v = np.geomspace(1e-6, 1.0, 50)
    np.testing.assert_array_equal(FRICTION.torque(-v), -FRICTION.torque(v))
    # At v = v_reg, far below v_s, the level is still the breakaway F_s: it has decayed toward F_c
    # by at most (F_s - F_c)(1 - exp(-(v_reg / v_s)^2)), 0.25 % of F_s - F_c here.
    v = FRICTION.regularization_velocity
    breakaway = FRICTION.static_torque * math.tanh(1.0) + FRICTION.viscous * v
    decay = (FRICTION.static_torque - FRICTION.coulomb) * (1 - math.exp(-((v / FRICTION.stribeck_velocity) ** 2)))
    assert breakaway - decay * math.tanh(1.0) - 1e-15 <= float(FRICTION.torque(v)) <= breakaway
    v_run = 10 * FRICTION.stribeck_velocity
    assert FRICTION.torque(v_run) == pytest.approx(FRICTION.coulomb + FRICTION.viscous * v_run, rel=1e-12)


@pytest.mark.parametrize("c", [CURVE, LINEAR], ids=["three-slope", "linear"])
def test_stiffness_curve_and_its_inverse(c, rng):
    t_max = 3 * (c.limit_torques[1] if c.limit_torques else 100.0)
    torques = np.concatenate([rng.uniform(-t_max, t_max, 300), [0.0, *c.limit_torques]])
    deltas = np.array([c.deflection(t) for t in torques])
    # The inverse, then the curve: the torque back to rounding of K3 * delta (|t| <= 3 T2).
    np.testing.assert_allclose(c.torque(deltas), torques, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(c.torque(deltas), _numpy_stiffness(deltas, c), rtol=1e-12, atol=1e-10)
    compiled = np.array([gear.stiffness_torque(d, *c.curve()) for d in deltas])
    np.testing.assert_allclose(compiled, c.torque(deltas), rtol=1e-14, atol=0)
    compiled_inv = np.array([gear.deflection(t, *c.deflection_arguments()) for t in torques])
    np.testing.assert_allclose(compiled_inv, deltas, rtol=1e-14, atol=0)


def test_transmission_error_and_its_slope(rng):
    theta = rng.uniform(-50, 50, 100)
    e, de = TE.error(theta)
    want = sum(a * np.sin(h * theta + p) for a, h, p in zip(TE.amplitudes, TE.harmonics, TE.phases, strict=True))
    np.testing.assert_allclose(e, want, rtol=0, atol=1e-18)  # |e| <= 1.5e-4 rad: rounding ~1e-20
    # The slope by central differences (step 1e-5 rad: truncation (h k)^3 a step^2 / 6 ~ 1e-13).
    step = 1e-5
    fd = (TE.error(theta + step)[0] - TE.error(theta - step)[0]) / (2 * step)
    np.testing.assert_allclose(de, fd, rtol=0, atol=1e-10)
    row = np.array([TE.amplitudes, TE.harmonics, TE.phases])
    got = np.array([gear.transmission_error(t, row) for t in theta])
    np.testing.assert_allclose(got[:, 0], e, rtol=1e-12, atol=1e-20)
    np.testing.assert_allclose(got[:, 1], de, rtol=1e-12, atol=1e-18)


def test_the_mechanism_header_is_named_in_order():
    assert K.HEADER_NAMES[0] == "H_KIND" and len(K.HEADER_NAMES) == K.HEADER == len(set(K.HEADER_NAMES))
    assert [getattr(K, name) for name in K.HEADER_NAMES] == list(range(K.HEADER))
    MI = np.arange(K.HEADER + 5)
    view = K.header_view(MI)
    assert view.H_NQ == K.H_NQ and view.H_F_DAMP == K.H_F_DAMP
