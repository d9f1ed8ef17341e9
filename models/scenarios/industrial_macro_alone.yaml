# The macro robot alone (a) on the industrial mechanism: the SCARA of industrial_macro_micro.yaml
# with its stage welded at nominal, the same law, encoders, feed-forward and end-point sensor, and
# a 5 Hz end-point loop on the SCARA's joints.
#
#   mami-drake simulate --scenario models/scenarios/industrial_macro_alone.yaml --out results/a
mechanism: industrial
plant:
  kind: exact
  actuation: ../industrial/scara_strain_wave.actuation.yaml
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
  # The drives' own position loops, as in the pair's file (the same drives for both).
  servo:
    joints: [scara_joint_1, scara_joint_2, scara_joint_3]
