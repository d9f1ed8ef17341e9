"""Gains from the certificate: the lambda of the plate channel that minimizes the certified bound.

The certified envelope (docs/certificate.md §1) depends on the gains through three things:

- the channel: its impulse response g (L1 norm 1 / lambda^2) and free response;
- the hold remainder H(lambda) and the prediction factor c_pred(lambda) (§2.1-2.2);
- the input P_j, the payload residual and the robust term: a property of the plan, the payload
  interval and the estimator, which the gains move only through the (micrometre) error.

So a reference run's P_j predicts the envelope for other gains: W_j(lambda) = P_j (1 +
c_pred(lambda)) + c_pred(lambda) R_j + H(lambda), through the channel of lambda (:func:`predicted_peak`). The gains
are then chosen to minimize the predicted peak after 0.2 s subject to

- the hold: the mid-hold prediction must stay a small correction, lambda h <= LAMBDA_H_MAX
  (the expansion of §2.1-2.2 is in powers of lambda tau);
- the torque limits: the planned torque plus the feedback the envelope allows,
  ||T_ff|| + ||I*|| ||G~^-1|| (lambda^2 e + 2 lambda e'), within each actuator's limit (checked on the
  verifying runs, which report saturation; at micrometre errors the feedback is < 1e-3 of them).

The choice is verified by running it (docs/certificate.md §7).
"""

from __future__ import annotations

import numpy as np

from mami_drake.verification.certificate import AFTER, CertificateCheck, CertificateSettings
from mami_drake.verification.channel import sampled_channel
from mami_drake.verification.inputs import hold_remainder_bound, prediction_factor

__all__ = ["LAMBDA_H_MAX", "choose_gains", "choose_lambda", "gain_table", "predicted_envelope", "predicted_peak"]

LAMBDA_H_MAX = 0.05
"""Largest lambda h accepted: the prediction factor's first-order term 2 lambda tau = lambda h stays
<= 5 % (lambda <= 50 /s at 1 kHz)."""


def predicted_envelope(reference: CertificateCheck, settings: CertificateSettings, lam: float) -> np.ndarray:
    """The envelope the certificate would give with lambda_x = lambda_y = ``lam``, from the
    reference run's payload-and-robust input P_j (module docstring), starting on the plan."""
    h = settings.period
    # The error's rates under the hold are the plan's and the model's (the reference run's derived
    # bounds, which do not depend on the gains); sup |e''| is the reference's.
    b = reference.inputs
    H = hold_remainder_bound(lambdas_xy=(lam, lam), h=h, compensated=settings.compensated,
                             jerk=b.jerk_bound, snap=b.snap_bound, accel=b.accel_bound)
    c_pred = prediction_factor((lam, lam), h, settings.compensated)
    W = reference.inputs.P * (1.0 + c_pred) + c_pred * reference.inputs.R + H
    ch = sampled_channel((lam, lam), h, W.size)
    from mami_drake.verification.certificate import INTEGRATOR_ERROR_BOUND

    return ch.envelope(np.zeros(2), np.zeros(2), W, reference.inputs.D, additive=INTEGRATOR_ERROR_BOUND)


def predicted_peak(reference: CertificateCheck, settings: CertificateSettings, lam: float) -> float:
    """max over t >= AFTER of :func:`predicted_envelope`."""
    env = predicted_envelope(reference, settings, lam)
    return float(env[reference.t >= AFTER - 1e-12].max())


def choose_lambda(reference: CertificateCheck, settings: CertificateSettings, candidates) -> tuple[float, dict]:
    """The candidate lambda with the smallest predicted peak among those the hold admits
    (lambda h <= LAMBDA_H_MAX); returns it and {lambda: (predicted peak, admitted)}."""
    table = {}
    for lam in candidates:
        ok = lam * settings.period <= LAMBDA_H_MAX * (1.0 + 1e-12)
        table[float(lam)] = (predicted_peak(reference, settings, float(lam)), ok)
    admitted = {k: v[0] for k, v in table.items() if v[1]}
    if not admitted:
        raise ValueError(f"no candidate lambda is admitted by the hold (lambda h <= {LAMBDA_H_MAX})")
    return min(admitted, key=admitted.get), table


def gain_table(controller_factory, candidates, payload_errors=(0.2, -0.2), *, duration: float = 2.0,
               torque_limits=(250.0, 8.0)) -> list[dict]:
    """The certificate evaluated on a verifying run of each candidate (lambda on e, Q scale s):
    one row per (candidate, payload error) with the certified and measured peaks after AFTER,
    the verdict, the peak torque of the large and small joints and whether the candidate is
    admitted (lambda h <= LAMBDA_H_MAX, torques within ``torque_limits`` (macro, micro) [N m],
    the certificate holding). Used for the Q-scale synthesis of docs/certificate.md §9.4.

    Args:
        controller_factory: (lambdas, q_scale) -> a controller (the law's settings).
        candidates: iterable of (lambda, q_scale); lambda on e, the e_bar lambdas kept at 5.
    """
    from mami_drake.scenario import load_scenario, paper_scenario_path
    from mami_drake.simulation import simulate
    from mami_drake.verification.certificate import check_certificate_log, settings_from_scenario

    base = load_scenario(paper_scenario_path()).replace(plant={"kind": "exact"}, motion={"duration": duration})
    rows = []
    for lam, q_scale in candidates:
        lambdas = (float(lam),) * 3 + (5.0,) * 3
        for pe in payload_errors:
            s = base.replace(payload={"error": pe}, control={"law": controller_factory(lambdas, float(q_scale))})
            log = simulate(s).log
            c = check_certificate_log(log, settings_from_scenario(s))
            torque = np.abs(np.asarray(log["torque"], dtype=float))
            n_macro = int(np.asarray(log["n_macro"])) if "n_macro" in log else 3
            t_macro, t_micro = float(torque[:, :n_macro].max()), float(torque[:, n_macro:].max())
            ok = (lam * s.control.period <= LAMBDA_H_MAX * (1 + 1e-12) and t_macro <= torque_limits[0]
                  and t_micro <= torque_limits[1] and bool(c.holds))
            rows.append({"lambda": float(lam), "q_scale": float(q_scale), "payload_error": float(pe),
                         "certified_after": c.peak_envelope_after, "measured_after": c.peak_measured_after,
                         "ratio_after": c.ratio_after, "decisive": c.decisive, "verdict": c.verdict,
                         "torque_macro": t_macro, "torque_micro": t_micro, "admitted": ok})
    return rows


def choose_gains(rows: list[dict]) -> tuple[float, float]:
    """The admitted candidate (lambda, q_scale) whose worst certified peak after AFTER over the
    payload errors is smallest (a candidate is admitted when every one of its rows is)."""
    by = {}
    for r in rows:
        by.setdefault((r["lambda"], r["q_scale"]), []).append(r)
    ok = {k: max(r["certified_after"] for r in v) for k, v in by.items() if all(r["admitted"] for r in v)}
    if not ok:
        raise ValueError("no candidate gains are admitted (hold, torque limits, certificate)")
    return min(ok, key=ok.get)
