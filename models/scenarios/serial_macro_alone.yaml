# The macro robot alone (a) on the serial type (docs/mechanisms.md):
# parallel_macro_alone.yaml with its mechanism replaced (the same size-32 gears, sensor and loops).
#
#   mami-drake simulate --scenario models/scenarios/serial_macro_alone.yaml --out results/run
mechanism: serial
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
