"""The controller and a simulated robot as two processes over LCM, in real time, with watchdogs.

- :mod:`~mami_drake.robot.settings`: the wire, the watchdogs, the safe hold, the wire's faults;
- :mod:`~mami_drake.robot.messages`: the messages (Drake's lcmt_iiwa_status / lcmt_iiwa_command,
  the project's mami_endpoint_t / mami_stage_t) and the systems that write them;
- :mod:`~mami_drake.robot.wire`: the receiving end of a channel, with the wire's faults;
- :mod:`~mami_drake.robot.robot_side`: the robot process (plant, sensors, the 10 kHz stage);
- :mod:`~mami_drake.robot.control_side`: the control process (the 1 kHz law);
- :mod:`~mami_drake.robot.lockstep`: both in one process over memq://, deterministic (tests).

docs/robot.md says how a lab wires its robot.
"""
