"""The end-point stage's 10 kHz side as one system: one compiled call per sample.

:class:`EndpointStageStep` does at each 10 kHz sample what the stage's separate systems do
together at that instant (:class:`~mami_drake.controller.EndpointFreshness`,
:class:`~mami_drake.control.macro_compensation.MacroCompensation`, the centring
:class:`~mami_drake.control.micro_loop.EndpointLoop` and the last one), each reading the values
before the instant's events, in one call of :func:`mami_drake.kernels.endpoint.stage_step`; its
outputs from two calls per context, in cache entries: the loops'
(:func:`~mami_drake.kernels.endpoint.stage_loop_outputs`, a feedthrough of the law's torque
alone, as the separate loops' ports are, so that a plant whose encoders depend on its actuation
closes no algebraic loop) and the compensation's
(:func:`~mami_drake.kernels.endpoint.stage_compensation_outputs`). The separate systems stay
what it is made of and its reference: it holds them
(not in a diagram) for their settings, their packed arrays and their Python methods, which run
where a compiled call fails (the mechanism's compiled step does not close, a singular matrix)
and raise the reference's error; the tests compare the two sample by sample. The 1 kHz law stays
its own system (its kernel, :class:`~mami_drake.control.sampled.SampledMamiController`): it reads
``law_reading``, ``period_torque`` and ``payload_regression`` and drives ``law_actuation``.

Nothing here knows a mechanism's sizes or parts: the loops and the compensation pack
themselves through the mechanism interface (:meth:`EndpointLoop._pack_compiled`,
:meth:`MacroCompensation._pack_compiled`).
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from mami_drake.control.callbacks import weak
from mami_drake.kernels.endpoint import stage_actuation, stage_compensation_outputs, stage_loop_outputs, stage_step

__all__ = ["EndpointStageStep", "fusable"]


def fusable(loop, centering, compensation) -> bool:
    """Whether :class:`EndpointStageStep` can run these parts: each has its compiled path, the
    compensation has no disturbance observer (its own 1 kHz state), and a centring loop before
    the last loop has its period and model period (both refresh the model from one step)."""
    parts = [p for p in (loop, centering, compensation) if p is not None]
    if any(p.compiled is None for p in parts):
        return False
    if compensation is not None and compensation._z is not None:
        return False
    return centering is None or (centering.settings.period == loop.settings.period
                                 and centering.settings.model_every == loop.settings.model_every)


class EndpointStageStep(LeafSystem):
    """The end-point stage's 10 kHz side in one system (module docstring).

    .. pydrake_system::

        name: EndpointStageStep
        input_ports:
        - encoders
        - law_actuation
        - desired
        - endpoint_pose
        - endpoint_valid
        - endpoint_stamp
        output_ports:
        - actuation
        - law_reading (with the compensation)
        - feedforward (with the compensation)
        - loop_diagnostics
        - centering_diagnostics (with a centring loop)
        - period_torque
        - payload_regression

    Inputs: ``encoders`` (the plant's state as the encoders give it), ``law_actuation`` (the
    1 kHz law's held torque, actuator order), ``desired`` (u_d, u_d_dot, u_d_ddot),
    ``endpoint_pose``, ``endpoint_valid``, ``endpoint_stamp`` (the end-point sensor's reading, flag
    and time stamp). Outputs: as the separate systems' ports of the same names (``actuation``:
    the last loop's; ``law_reading`` / ``feedforward``: the compensation's ``link_state`` /
    ``feedforward``; ``period_torque``, ``payload_regression``: the last loop's).

    State (discrete, updated every loop period from t = 0, and by a forced update): each loop's
    diagnostics and memory (EndpointLoop's), the centring loop's first when it has one.

    Args: loop, centering (or None), compensation (or None): the stage's parts, built as
    :class:`~mami_drake.controller.MamiControllerDiagram` builds them; freshness: the
    :class:`~mami_drake.controller.EndpointFreshness` whose bounds it applies. The parts must be
    :func:`fusable`.
    """

    def __init__(self, *, loop, centering, compensation, freshness):
        super().__init__()
        if not fusable(loop, centering, compensation):
            raise ValueError("EndpointStageStep needs parts with compiled paths (fusable)")
        self.loop, self.centering, self.compensation = loop, centering, compensation
        self.max_lead, self.max_age = freshness.max_lead, freshness.max_age
        model = loop.model
        self.model = model
        n, m = model.n_phi, model.task_dim
        nx = model.num_positions + model.num_velocities
        self._n, self._nx = n, nx
        MF, MI, LFl, LIl = loop.compiled
        LFc, LIc = (LFl, LIl) if centering is None else centering.compiled[2:]
        CF, CI = (np.zeros(1), np.zeros(1, dtype=np.int64)) if compensation is None else compensation.compiled[2:]
        self._args = (MF, MI, CF, CI, compensation is not None, LFc, LIc, centering is not None, LFl, LIl)
        self.encoders_input = self.DeclareVectorInputPort("encoders", nx)
        self.law_actuation_input = self.DeclareVectorInputPort("law_actuation", n)
        self.desired_input = self.DeclareVectorInputPort("desired", 3 * m)
        self.pose_input = self.DeclareVectorInputPort("endpoint_pose", m)
        self.valid_input = self.DeclareVectorInputPort("endpoint_valid", 1)
        self.stamp_input = self.DeclareVectorInputPort("endpoint_stamp", 1)
        sizes = [sum(s for _, s in loop.diagnostics_layout), loop.memory_size]
        self._loop_diag = self.DeclareDiscreteState(sizes[0])
        self._loop_mem = self.DeclareDiscreteState(sizes[1])
        if centering is not None:
            self._cent_diag = self.DeclareDiscreteState(sum(s for _, s in centering.diagnostics_layout))
            self._cent_mem = self.DeclareDiscreteState(centering.memory_size)
        else:  # unused: the compiled call's placeholders
            self._cent_diag = self._cent_mem = None
            self._placeholder = (np.zeros(loop.memory_size), np.zeros(sizes[0]))
        self._i_loop_diag, self._i_loop_mem = int(self._loop_diag), int(self._loop_mem)
        if centering is not None:
            self._i_cent_diag, self._i_cent_mem = int(self._cent_diag), int(self._cent_mem)
        h = loop.settings.period
        self.DeclarePeriodicDiscreteUpdateEvent(h, 0.0, weak(self._update))
        self.DeclareForcedDiscreteUpdateEvent(weak(self._update))
        self.DeclareInitializationDiscreteUpdateEvent(weak(self._initialize))
        self._scratch = self.DeclareCacheEntry(
            "model_scratch",
            ValueProducer(allocate=lambda: AbstractValue.Make(model.make_scratch()), calc=lambda c, v: None),
            {self.nothing_ticket()},
        )
        diag_sizes = (sizes[0], 0 if centering is None else sum(s for _, s in centering.diagnostics_layout))
        reg = loop.payload_regression_output.size()
        state_tickets = {self.discrete_state_ticket(g) for g in (self._loop_diag, self._loop_mem, self._cent_diag,
                                                                 self._cent_mem) if g is not None}
        law_ticket = self.input_port_ticket(self.law_actuation_input.get_index())
        # The loops' outputs: a feedthrough of the law's torque alone (as the separate loops'), so
        # that a plant whose encoders depend on its actuation closes no algebraic loop through them.
        self._loop_outputs = self.DeclareCacheEntry(
            "loop_outputs",
            ValueProducer(allocate=lambda: AbstractValue.Make((np.zeros(n), np.zeros(diag_sizes[0]),
                                                               np.zeros(diag_sizes[1]), np.zeros(n), np.zeros(reg))),
                          calc=self._calc_loop_outputs), state_tickets | {law_ticket})
        # The compensation's: the encoders, the motion and the law's torque as well.
        tickets = state_tickets | {self.input_port_ticket(p.get_index())
                                   for p in (self.encoders_input, self.law_actuation_input, self.desired_input)}
        self._compensation_outputs = self.DeclareCacheEntry(
            "compensation_outputs",
            ValueProducer(allocate=lambda: AbstractValue.Make((np.zeros(nx), np.zeros(n))),
                          calc=self._calc_compensation_outputs), tickets)

        def port(name, size, entry, k):
            return self.DeclareVectorOutputPort(
                name, BasicVector(size), lambda c, o: o.SetFromVector(entry.Eval(c)[k]), {entry.ticket()})

        # The plant's torque by its own compiled call (the loops' latched torque on the law's): what
        # a loop by hand reads every sample, without the diagnostics' cache entry.
        self.actuation_output = self.DeclareVectorOutputPort(
            "actuation", BasicVector(n), weak(self._calc_actuation), state_tickets | {law_ticket})
        self.law_reading_output = self.feedforward_output = self.centering_diagnostics_output = None
        if compensation is not None:
            self.law_reading_output = port("law_reading", nx, self._compensation_outputs, 0)
            self.feedforward_output = port("feedforward", n, self._compensation_outputs, 1)
        self.loop_diagnostics_output = port("loop_diagnostics", diag_sizes[0], self._loop_outputs, 1)
        if centering is not None:
            self.centering_diagnostics_output = port("centering_diagnostics", diag_sizes[1], self._loop_outputs, 2)
        self.period_torque_output = port("period_torque", n, self._loop_outputs, 3)
        self.payload_regression_output = port("payload_regression", reg, self._loop_outputs, 4)

    # ------------------------------------------------------------------ the state
    def _states(self, get):
        """(mem_c, diag_c, mem_l, diag_l) through ``get(group)`` (placeholders without centring)."""
        if self.centering is None:
            mem_c, diag_c = self._placeholder
        else:
            mem_c, diag_c = get(int(self._cent_mem)), get(int(self._cent_diag))
        return mem_c, diag_c, get(int(self._loop_mem)), get(int(self._loop_diag))

    def _inputs(self, context):
        return (self.encoders_input.Eval(context), self.law_actuation_input.Eval(context),
                self.desired_input.Eval(context), self.pose_input.Eval(context),
                float(self.valid_input.Eval(context)[0]), float(self.stamp_input.Eval(context)[0]))

    def _update(self, context, discrete_state) -> None:
        xs, law, d, pose, valid, stamp = self._inputs(context)
        value = discrete_state.get_mutable_value
        if self.centering is None:
            mem_c, diag_c = self._placeholder
        else:
            mem_c, diag_c = value(self._i_cent_mem), value(self._i_cent_diag)
        if stage_step(*self._args, self.max_lead, self.max_age, context.get_time(), xs, law, d, pose, valid, stamp,
                      mem_c, diag_c, value(self._i_loop_mem), value(self._i_loop_diag)) != 0:
            self._reference_update(context, discrete_state)

    def _calc_actuation(self, context, output) -> None:
        _, _, _, _, _, LFc, LIc, has_centering, LFl, LIl = self._args
        state = context.get_discrete_state
        mem_c = self._placeholder[0] if self._cent_mem is None else state(self._cent_mem).value()
        stage_actuation(LFc, LIc, has_centering, LFl, LIl, self.law_actuation_input.Eval(context), mem_c,
                        state(self._loop_mem).value(), output.get_mutable_value())

    def _calc_loop_outputs(self, context, value) -> None:
        mem_c, diag_c, mem_l, diag_l = self._states(lambda g: context.get_discrete_state(g).value())
        _, _, _, _, _, LFc, LIc, has_centering, LFl, LIl = self._args
        stage_loop_outputs(LFc, LIc, has_centering, LFl, LIl, self.law_actuation_input.Eval(context), mem_c, diag_c,
                           mem_l, diag_l, *value.get_mutable_value())

    def _calc_compensation_outputs(self, context, value) -> None:
        link, ff = value.get_mutable_value()
        mem_c, _, mem_l, _ = self._states(lambda g: context.get_discrete_state(g).value())
        MF, MI, CF, CI, _, LFc, LIc, has_centering, LFl, LIl = self._args
        xs = self.encoders_input.Eval(context)
        law = self.law_actuation_input.Eval(context)
        d = self.desired_input.Eval(context)
        if stage_compensation_outputs(MF, MI, CF, CI, LFc, LIc, has_centering, LFl, LIl, xs, law, d, mem_c, mem_l,
                                      link, ff) != 0:
            # The compensation's compiled step failed: its Python path.
            applied = self._loop_outputs.Eval(context)[0]
            link[:], ff[:] = self._reference_compensation(context, xs, applied, d, law)

    # ------------------------------------------------------------------ the reference (Python) path
    def _reference_compensation(self, context, xs, applied, desired, law):
        """The compensation's ``link_state`` and ``feedforward`` on its Python path."""
        comp = self.compensation
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        xs = np.array(xs, dtype=float)
        theta, thetadot = comp._phi_of(xs)
        rotor = None
        if np.any(comp._rotor > 0):
            rotor = comp.rotor_torque(xs, None if comp.rotor_feedback else desired, scratch,
                                      law_actuation=law if comp.rotor_feedback else None)
        applied_phi = np.empty(self._n)
        applied_phi[comp._actuator_phi] = applied
        link = xs.copy()
        link[comp._iq] = comp.link_angles(theta, thetadot, applied_phi, rotor)
        f = comp.friction_torque(thetadot)
        if rotor is not None:
            f = f + rotor
        return link, f[comp._actuator_phi]

    def _reference_update(self, context, discrete_state) -> None:
        """The sample on the parts' Python paths (what the separate systems' updates do)."""
        xs, law, d, pose, valid, stamp = self._inputs(context)
        t = context.get_time()
        age = t - stamp
        v = valid if -self.max_lead <= age <= self.max_age else 0.0
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        mem_c, _, mem_l, _ = self._states(lambda g: context.get_discrete_state(g).CopyToVector())
        loop, cent = self.loop, self.centering
        if cent is None:
            loop_law, loop_interval = np.array(law), loop.derived_interval(law, mem_l)
        else:
            loop_law = cent.received(cent._law_phi(law), mem_c)[0][cent._actuator_phi]
            ilaw = cent._law_phi(cent.derived_interval(law, mem_c))
            loop_interval = cent.received(ilaw, mem_c)[0][cent._actuator_phi]
        link, ff = np.array(xs, dtype=float), None
        if self.compensation is not None:
            applied = loop.received(loop._law_phi(loop_law), mem_l)[0][loop._actuator_phi]
            link, ff = self._reference_compensation(context, xs, applied, d, law)
        if cent is not None:
            _, diag, mem = cent.compute(t, link, law, d, pose, v, mem_c, scratch=scratch,
                                        law_interval=cent.derived_interval(law, mem_c))
            discrete_state.get_mutable_vector(self._cent_diag).SetFromVector(diag)
            discrete_state.get_mutable_vector(self._cent_mem).SetFromVector(mem)
        _, diag, mem = loop.compute(t, link, loop_law, d, pose, v, mem_l, scratch=scratch, feedforward=ff,
                                    law_interval=loop_interval)
        discrete_state.get_mutable_vector(self._loop_diag).SetFromVector(diag)
        discrete_state.get_mutable_vector(self._loop_mem).SetFromVector(mem)

    def _initialize(self, context, discrete_state) -> None:
        """As the separate loops' initialization: nothing latched, each loop's model at the
        encoders it reads (the law's reading, at the zero state), its diagnostics' ``valid`` 1."""
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        zero_c, zero_l = (None if self.centering is None else np.zeros(self.centering.memory_size),
                          np.zeros(self.loop.memory_size))
        xs = np.array(self.encoders_input.Eval(context), dtype=float)
        law = self.law_actuation_input.Eval(context)
        link = xs
        if self.compensation is not None:
            applied = np.array(law, dtype=float)
            if self.centering is not None:
                c = self.centering
                applied = c.received(c._law_phi(applied), zero_c)[0][c._actuator_phi]
            applied = self.loop.received(self.loop._law_phi(applied), zero_l)[0][self.loop._actuator_phi]
            link, _ = self._reference_compensation(context, xs, applied, self.desired_input.Eval(context), law)
        for loop, diag_g, mem_g in ((self.centering, self._cent_diag, self._cent_mem),
                                    (self.loop, self._loop_diag, self._loop_mem)):
            if loop is None:
                continue
            mem = np.zeros(loop.memory_size)
            loop._refresh_model(link, mem, scratch)
            diag = np.zeros(sum(s for _, s in loop.diagnostics_layout))
            diag[loop.diagnostics_slices()["valid"]] = 1.0
            discrete_state.get_mutable_vector(diag_g).SetFromVector(diag)
            discrete_state.get_mutable_vector(mem_g).SetFromVector(mem)
