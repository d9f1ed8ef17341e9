"""The log of a finished run: :func:`collect_log` and the named arrays :data:`LOG_FIELDS`."""

from __future__ import annotations

import numpy as np

from mami_drake.diagram import BuiltDiagram

__all__ = ["LOG_FIELDS", "collect_log"]

LOG_FIELDS = (
    "t",
    "phi",
    "phidot",
    "q",
    "u",
    "u_d",
    "u_hat",
    "e",
    "e_bar",
    "eps",
    "eps_dot",
    "torque",
    "V",
    "n_macro",
    "phi_labels",
    "payload_mass_nominal",
    "payload_mass_true",
    "payload_mass_true_at",
    "torque_limit",
    "saturated",
    "state_from_sensors",
    "prismatic",
    "phi_lower",
    "phi_upper",
)
"""Named arrays every run's log (``log.npz``) has; each time series has one row per sample
time ``t``. ``n_macro`` (a scalar) splits phi's columns; ``phi_labels`` names them;
``payload_mass_nominal`` and ``payload_mass_true`` are the controller's and the plant's;
``state_from_sensors`` (a scalar) whether the controller read encoders (or an observer) instead
of the plant's state; ``prismatic`` which of phi's entries slide (their phi in m, their effort
in N; the others turn: rad, N m); ``phi_lower``, ``phi_upper`` the joints' position limits
(+-inf where none), in phi's order. A log
also holds every diagnostic the run's law declares (the robust law: ``torque_robust``,
``alpha``, ``beta``, ``gamma``, ``delta``, ``z_norm``)."""


def collect_log(built: BuiltDiagram, context) -> dict:
    """The named arrays of a finished run, one row per logged sample."""
    logs = {k: lg.FindLog(context) for k, lg in built.loggers.items()}
    t = logs["state"].sample_times()
    n = len(t)

    def data(name):
        return logs[name].data().T[:n]

    model = built.controller_model
    m = model.task_dim
    state = data("state")
    nq = model.num_positions
    q = state[:, :nq]
    meas = [model.measured(x) for x in state]
    phi = np.array([mm.phi for mm in meas]).reshape(n, model.n_phi)
    phidot = np.array([mm.phidot for mm in meas]).reshape(n, model.n_phi)
    desired = data("desired")
    diag = data("diagnostics")
    if built.diagnostics_lag:
        # Row k+1 holds the evaluation at t_k; the last instant's is evaluated now.
        sampled = built.sampled_controller
        _, last, _ = sampled.EvalPeriod(sampled.GetMyContextFromRoot(context))
        diag = np.vstack([diag[1:], last[None, :]])
    log = {"t": t, "phi": phi, "phidot": phidot, "q": q, "u_d": desired[:, :m]}
    for name, sl in built.controller.diagnostics_slices().items():
        col = diag[:, sl]
        log[name] = col[:, 0] if sl.stop - sl.start == 1 else col
    log["torque_limit"] = np.asarray(built.torque_limits, dtype=float)
    log["saturated"] = np.any(np.abs(log["torque"]) > log["torque_limit"], axis=1)
    log["state_from_sensors"] = np.array(bool(built.scenario.sensors.active))
    log["e"] = log["eps"][:, 0:m]
    log["e_bar"] = log["eps"][:, m : 2 * m]
    log["n_macro"] = np.array(model.n_macro)
    log["payload_mass_nominal"] = np.array(model.payload_mass)
    log["payload_mass_true"] = np.array(built.plant_model.payload_mass)
    step_time = built.scenario.payload.step_time
    truth = np.full(n, float(built.plant_model.payload_mass))
    if step_time is not None:
        truth[t >= step_time - 1e-12] *= 1.0 + built.scenario.payload.step
    log["payload_mass_true_at"] = truth
    log["phi_labels"] = np.array(model.phi_labels)
    prismatic = set(getattr(model, "prismatic_joints", ()))
    log["prismatic"] = np.array([name in prismatic for name in model.actuator_names], dtype=bool)
    log["phi_lower"] = np.asarray(model.phi_lower, dtype=float)
    log["phi_upper"] = np.asarray(model.phi_upper, dtype=float)
    if built.motor_logger is not None:
        from mami_drake.plants.actuated import motor_log

        log.update(motor_log(built, context, n))
    if built.endpoint is not None:
        from mami_drake.control.endpoint_stage import endpoint_log

        log.update(endpoint_log(built.endpoint, context))  # the end-point stage's rows (its own period)
    return log


