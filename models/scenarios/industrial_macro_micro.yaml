# The macro-micro pair (b) on the industrial mechanism: a SCARA on strain-wave-geared servo
# actuators sized to each joint (../industrial/scara_strain_wave.actuation.yaml) carrying a
# flexure XY + theta stage, with motor-side encoders and the 10 kHz end-point sensor.
# docs/industrial_mechanism.md, "In the micro-stage study".
#
#   mami-drake simulate --scenario models/scenarios/industrial_macro_micro.yaml --out results/b
#
# Its loops differ from the paper mechanism's (parallel_macro_micro.yaml):
# - centring at 3 Hz: at 1 Hz the SCARA's own error at the motion's deceleration (0.77 s, +20 %
#   payload) exceeds the stage's usable 0.8 mm and the stage sits at its stroke; at 3 Hz it uses
#   0.24 mm, still well below the SCARA's 17-37 Hz motor-side modes;
# - the micro loop at 70 Hz with its observer at 5x (350 Hz): at 50 Hz / 3x the plate keeps the
#   gears' transmission error at 15-40 Hz.
mechanism: industrial
plant:
  kind: exact
  actuation: ../industrial/scara_strain_wave.actuation.yaml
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
  integration_scheme: runge_kutta5
  accuracy: 1.0e-10
endpoint:
  sensor:
    enabled: true
  compensation:
    enabled: true
  centering:
    enabled: true
    bandwidth: 3.0
  loop:
    enabled: true
    joints: micro
    # 70 Hz (observer 350 Hz): at 60 Hz a 1 arcmin p-p transmission error twice per wave-generator
    # turn left 2.08 / 2.21 um on the paper's / the 0.12 m, 0.6 Hz motion (2.04 um at -20 % for a
    # second phase draw); at 70 Hz 1.77 / 1.84 / 1.81 um, and the nominal plant 1.43 -> 1.49 um
    # (+20 %), 1.55 -> 1.69 um (-20 %): the 1 um sensor's noise through the faster loop
    # (docs/micro_stage.md section 8). 80 Hz: 1.81 um on the first, nominal 1.62 um.
    bandwidth: 70.0
    observer_ratio: 5.0
    # Also cancel a once-per-wave-generator-turn error (the wave generator's eccentricity: inside
    # the datasheet's accuracy figure, not in the shipped file): on a 1 arcmin p-p one, (b) 2.66 ->
    # 1.72 um (docs/micro_stage.md section 7).
    extra_harmonics: [1.0]
  # The drives' own position loop on each macro joint's encoder, at a quarter of the joint's
  # first torsional mode (shoulder 4.8, elbow 7.6, quill 18.3 Hz): with every friction doubled the
  # law's task-space stiffness let the elbow and the quill stick (10 mrad behind, the stage at its
  # stroke, 1.8 mm); with the loops 1.42 um, and the nominal plant 1.49 -> 1.43 um, (a) 104 -> 75 um
  # (+20 %, paper motion, 2 s; docs/micro_stage.md section 6). (a) inherits it from this file.
  servo:
    joints: [scara_joint_1, scara_joint_2, scara_joint_3]
