# The macro robot alone (a) on the paper's mechanism: the same plant as the pair (b)
# (parallel_macro_micro.yaml) with its micro joints welded at nominal (a mechanical lock: a
# 3-DOF robot with 3 actuators), the same adaptive law on the same encoders with the same
# deflection and friction feed-forward, and the same end-point sensor feeding a 5 Hz end-point
# loop on the macro joints (its best stable bandwidth: `mami-drake microstage --macro-sweep`).
#
#   mami-drake simulate --scenario models/scenarios/parallel_macro_alone.yaml --out results/a
mechanism: parallel
plant:
  kind: exact
  actuation: ../macro_strain_wave_32.actuation.yaml
  welded: micro
payload:
  error: 0.2
motion:
  duration: 2.0
control:
  law: !Adaptive {}
simulator:
  integration_scheme: runge_kutta5
  accuracy: 1.0e-10
endpoint:
  sensor:
    enabled: true
  compensation:
    enabled: true
  loop:
    enabled: true
    joints: macro
    lock_micro: true
    lock_servo: false
    bandwidth: 5.0
    transmission_error_cancellation: false
