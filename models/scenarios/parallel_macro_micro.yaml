# The macro-micro pair (b) on the paper's mechanism, built as a real one: every macro joint on
# a size-32 strain-wave gear (compliance, friction, transmission error, rotor, current loop:
# ../macro_strain_wave_32.actuation.yaml), motor-side encoders, and a 10 kHz end-point sensor
# (a three-axis interferometer, 1 um noise) feeding the 10 kHz micro loop. docs/micro_stage.md.
#
#   mami-drake simulate --scenario models/scenarios/parallel_macro_micro.yaml --out results/b
#
# The controller (mami_drake.controller.make_controller builds all of it as one Diagram):
# - the adaptive law at 1 kHz on the encoders, corrected for the deflection the nominal
#   stiffness predicts, with the nominal friction and rotor feed-forward (compensation);
# - a 1 Hz macro loop on the virtual end effector that keeps the micro joints near nominal
#   (centering), well below the gears' ~20 Hz torsional mode;
# - the 50 Hz micro loop at 10 kHz on the end-point sensor (loop), its observer at 4x, cancelling
#   the gears' transmission error at twice per wave-generator turn (amplitude and phase learnt).
# The figure: metrics.json's endpoint.peak_position_error_after_settle (||e_xy|| after 0.2 s).
mechanism: parallel
plant:
  kind: exact
  actuation: ../macro_strain_wave_32.actuation.yaml
payload:
  error: 0.2
motion:
  duration: 2.0
control:
  # The adaptive law, its payload estimate regressed on the link angles the micro loop rebuilds
  # from the end-point reading (the encoders miss the gears' deflection: regressed on them the
  # estimate ends at its bound, 24 kg for a true 36 kg; docs/adaptive.md section 6).
  law: !Adaptive
    estimator: {regression: endpoint}
simulator:
  # The realistic plant's integrator: the gears' modes and the transmission error's ripple are
  # smooth, and the fifth-order scheme resolves them in a fifth of RK3's steps at the same
  # plate accuracy (docs/macro_actuation.md, "Cost").
  integration_scheme: runge_kutta5
  accuracy: 1.0e-10
endpoint:
  sensor:
    enabled: true
  compensation:
    enabled: true
  centering:
    enabled: true
    bandwidth: 1.0
  loop:
    enabled: true
    joints: micro
    bandwidth: 50.0
    # The observer at 4x the bandwidth (200 Hz; the loop's default is 3): at 3 the pair missed
    # 2 um on plants it was not tuned to (a 1 arcmin p-p transmission error twice per
    # wave-generator turn: 2.28 / 2.48 um on the paper's / a 0.12 m, 0.6 Hz motion; friction
    # doubled on the second motion: 2.14 um); at 4 every row holds (docs/micro_stage.md section 7).
    observer_ratio: 4.0
    # The cancellation's coefficients are the harmonic's displacement at the plate, kept through
    # the velocity reversals (the loop's default learns the cancelling acceleration, faded out
    # below 20 Hz): on a 1 arcmin p-p error twice per wave-generator turn on the 0.12 m, 0.6 Hz
    # motion, (b) 2.05 -> 1.64 um (docs/micro_stage.md section 8). The industrial mechanism keeps
    # the default: there it costs 2.08 -> 4.27 um on the same error.
    harmonic_displacement: true
