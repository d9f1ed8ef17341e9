# The paper's motion (section 3.4) on the serial type of the paper's Fig. 1 (models/serial/: a
# planar 3R macro arm carrying a 3R micro wrist), under the adaptive law on the exact plant, as
# a mami-drake scenario; `mami-drake simulate --mechanism serial` starts from it. Fields left
# out keep their defaults (models/scenarios/paper.yaml lists them all; docs/scenario.md).
#
#   mami-drake simulate --scenario models/scenarios/serial.yaml --out results/serial
#
# Why not the robust law, the parallel type's default: the wrist is 5x lighter than the
# parallel type's small links, so the weighted robust gain is far above what a 1 ms hold
# follows; at 1 kHz it chatters (TV(T) 34x / 61x T^s alone's) and violates its V bound (README,
# "The serial type of Fig. 1"). The adaptive law tracks to 11.8 / 16.9 um at +-20 % there.

mechanism: serial

plant:
  kind: exact

payload:
  error: 0.2

control:
  law: !Adaptive
    relative_mass_uncertainty: 0.2
  period: 0.001
