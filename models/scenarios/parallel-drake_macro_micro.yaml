# The macro-micro pair (b) on the paper's mechanism built through the generic Drake-model path (docs/mechanisms.md):
# parallel_macro_micro.yaml with its mechanism replaced (the same size-32 gears, sensor and loops).
# Measured (2 s, +20 %, exact plant; mami-drake microstage --mechanism parallel-drake --cases 'macro_micro+20%,macro_alone+20%'):
# 1.14 um after 0.2 s against (a)'s 362 um, as the built-in parallel mechanism.
#
#   mami-drake simulate --scenario models/scenarios/parallel-drake_macro_micro.yaml --out results/run
mechanism: parallel-drake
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
