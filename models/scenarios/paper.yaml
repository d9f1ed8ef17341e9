# The simulation of the paper's section 3.4 (W. Cho, "Control of a High Precision
# Macro-Micro Robotic Manipulator System"), as a mami-drake scenario.
#
#   mami-drake simulate --scenario models/scenarios/paper.yaml --out results/paper
#   mami-drake reproduce --scenario models/scenarios/paper.yaml --out results
#
# Every field of mami_drake.scenario.Scenario is written out, in its group (docs/scenario.md);
# a scenario file may hold any subset (the rest keep their defaults). This file equals
# Scenario() field by field (tests/test_scenario.py checks it). Values marked "paper" are
# the paper's; values marked "project" are choices the printed paper leaves open or gets
# wrong (README, "Where the printed paper was corrected"; docs/paper-errata.md).

# --- the mechanism ------------------------------------------------------------------
# paper (section 3.4): the three-leg parallel-type MAMI manipulator (models/mami_parallel.sdf).
# Others: "serial" (the serial type of Fig. 1, models/serial/), "parallel-drake" (the same
# SDF through Drake's own kinematics), "industrial", or the path of a mechanism description *.yaml.
mechanism: parallel

# --- the plant ----------------------------------------------------------------------
plant:
  # project: "sap" is the model's discrete MultibodyPlant (SAP loop closures, compliance
  # ~1e-5 m at 1 ms); "exact" integrates the reduced dynamics of Eq. 1 with error control.
  kind: sap
  # project: the SAP plant's period [s]. 1e-3 is the previous release's setting, where the
  # controller runs at every plant step; 1e-4 under a 1 kHz controller judges smaller errors.
  time_step: 0.001
  # project: each joint's motor, gear and drive: null (the mechanism description's own
  # actuation: section; the paper's ideal actuators where it has none, as for "parallel"),
  # "ideal", or the path of a file with an actuation: section, e.g.
  # models/macro_strain_wave_32.actuation.yaml (docs/macro_actuation.md).
  actuation: null
  # project: the plant off its actuation file, a plant the controller was not tuned to
  # (stiffness, friction and transmission-error amplitude factors, a phase shift [rad]); {}: none.
  deviation: {}
  # project: a joint group welded at its initial angles in the exact plant ("micro": the macro
  # robot alone, a 3-DOF robot with 3 actuators); null: none (the paper's).
  welded: null

# --- the desired motion (Eqs. 117-119) and the start -----------------------------------
# x_d = x_0 + A (1 - cos 2 pi f t), y_d = y_0 + A (1 - cos 2 pi f t), theta_d = theta_0,
# about the mechanism's home pose (x_0, y_0, theta_0).
motion:
  # paper: A [m] (Eqs. 117-118).
  amplitude: 0.15
  # paper (section 3.4): f [Hz].
  frequency: 0.5
  # paper (Eqs. 117-119): the direction d of u_d = u_0 + A d (1 - cos 2 pi f t), x and y
  # alike, theta held. (0, 1, 0) moves the plate along y, toward leg 1's stretched pose (the
  # near-singular hard case; a plan that passes too near a singular pose is refused).
  path_direction: [1.0, 1.0, 0.0]
  # paper (section 3.4: 0 <= t <= 2 s): simulated time [s], and the length of the motion.
  duration: 2.0
  # paper: the end effector starts at home on the trajectory (zero error): (dx [m], dy [m],
  # dtheta [rad]) offsets it, small joints at their nominal phi_s0.
  initial_offset: [0.0, 0.0, 0.0]

# --- the payload --------------------------------------------------------------------
payload:
  # paper (section 3.4: 20 %): the plant's payload mass is m~ (1 + error).
  error: 0.2
  # The controller's payload mass m~ [kg]: null means the model file's (section 3.4: the
  # parallel SDF's 30 kg plate).
  nominal_mass: null
  # project: a step in the plant's payload mid-run (a payload picked up or dropped): when [s]
  # (null: never) ...
  step_time: null
  # project: ... and its relative size: the payload mass becomes (1 + this) times what it was.
  step: 0.0

# --- the actuators' torque limits (a saturation at the plant's input) -------------------
limits:
  # project: each macro actuator's limit [N m]; null: the mechanism's default (the parallel
  # mechanism: 250 N m, about twice the paper motion's peak of 126-137 N m); .inf: unlimited.
  torque_macro: null
  # project: each micro actuator's (the parallel mechanism: 8 N m, about twice the paper
  # motion's peak of 3.7-3.9 N m).
  torque_micro: null

# --- the controller -----------------------------------------------------------------
control:
  # The law: a tagged union, one member per registered law. Theorem 1: T = T^s + T^r, the
  # stabilizing term (Eq. 86) plus the robust term (Eqs. 87-91). Others: !ResolvedAcceleration
  # (Luh 1980, the paper's baseline), !MinimumTorque (Prop. 2), !MamiDecomposition (Prop. 4),
  # !Stabilizing (T^s alone), !Adaptive (an on-line payload estimate plus a robust term about
  # it; docs/adaptive.md).
  law: !Robust
    # paper (Eqs. 115-116): lambda for e (x, y, theta) then e_bar (x, y, theta). The gains
    # are K_p = diag(-lambda^2) (Eq. 110) and K_v = diag(-2 lambda): Eq. 111 prints +2 lambda,
    # which makes A_hat unstable (double eigenvalue +lambda; docs/paper-errata.md §3.1).
    lambdas: [10.0, 10.0, 10.0, 5.0, 5.0, 5.0]
    # project: Q = s diag(lambda_i, 1) per pair (Eq. 113 is s = 1). With s = 1 the ultimate
    # bound on ||x|| is about 3 (m, rad): the theorem guarantees almost nothing. 2e4 is
    # the largest s at which, at 1 kHz and +-20 % payload error, ||z|| never saturates
    # (no chattering); README "Trade-off: the scale of Q".
    q_scale: 2.0e4
    # project: "weighted" is the inertia-weighted robust term z = alpha_o beta L^-1 w,
    # T^r = -beta L sat(z) with I~ = L L^T (docs/paper-errata.md §3.9), for which
    # Assumption 1 holds. "paper" is Eqs. 88-91 as printed; its Gerschgorin alpha (Eq. 107)
    # is negative on this mechanism, so that run is refused (docs/paper-errata.md §3.8).
    form: weighted
    # paper: the bounds delta, gamma of Eqs. 96 and 105 use the true plant's I* and N
    # ("oracle"), as the paper's simulation evidently did. "interval" bounds them over every
    # payload mass m with |m - m~| <= r m~ from the nominal model alone (deployable).
    bounds: oracle
    # paper (section 3.4: +-20 % payload error): r of the interval bounds.
    relative_mass_uncertainty: 0.2
  # project (the paper names no rate; 1 kHz is a common robot loop): the sample period [s];
  # the torque is held between samples (equal to plant.time_step on SAP: no hold, the
  # controller evaluated at every plant step).
  period: 0.001
  # exact plant only: "sampled" holds the torque for the period, "continuous" does not.
  sampling: sampled
  # project: false evaluates the law at the measured state; true at the state predicted for
  # the middle of each hold (docs/hold_compensation.md); null, the law's default (on for the
  # adaptive law only).
  hold_compensation: null
  # project: the controller's desired motion: "internal" (the planned motion above, a source
  # inside the controller) or "input" (a lab's own planner feeds it; mami_drake.controller).
  desired_motion: internal
  # project: "compiled" (one compiled kernel call per control period, the trajectory in
  # Drake's C++ systems), "python" (the same wiring, the Python law) or "reference" (the
  # previous release's wiring: a feedthrough controller and zero-order holds). The three
  # agree to rounding (tests/test_sampled_controller.py).
  backend: compiled

# --- the encoders the controller reads -----------------------------------------------
# project: {counts_per_revolution, noise [rad], velocity: plant | difference | difference2 |
# filtered | observer, filter_time [s], observer: {...}, encoders: motor | link}; {} is the
# plant's own state (the paper's).
sensors: {}

# --- the end-point sensor and what the controller builds on it (docs/micro_stage.md) --------
# project: none in the paper's simulation. The macro-micro pair (b) and the macro robot alone
# (a) on a realistic macro: models/scenarios/<mechanism>_macro_micro.yaml / _macro_alone.yaml.
endpoint:
  # A three-axis interferometer on the plate at 10 kHz (noise, latency, resolution, dropouts).
  sensor: {enabled: false}
  # The macro joints' deflection and friction feed-forward from a nominal actuation file.
  compensation: {enabled: false}
  # A slow macro loop on the virtual end effector (Eq. 13) that re-centres the micro stage.
  centering: {enabled: false}
  # The last loop before the plant: the 10 kHz micro loop (b) or a macro end-point loop (a).
  loop: {enabled: false}
  # The macro drives' own position loops on their encoders (the model's actuator names; []: none).
  servo: {joints: []}

# --- Drake's SimulatorConfig, applied with ApplySimulatorConfig to every run ----------
# On the exact plant it is the integrator (one setting for simulate, Monte Carlo and the
# trade-off). Fields left out keep Drake's SimulatorConfig defaults.
simulator:
  # project: Drake's default error-controlled integrator (Runge-Kutta 3).
  integration_scheme: runge_kutta3
  # project: its largest step [s], capped at control.period (a step never crosses a sample).
  max_step_size: 0.001
  # project: its target accuracy, far below the micron errors it judges.
  accuracy: 1.0e-08
  # project: error control on (off: fixed steps of max_step_size).
  use_error_control: true
  # Drake's: as fast as possible, no publish at every step.
  target_realtime_rate: 0.0
  publish_every_time_step: false

# project: seed of any random choice (encoder noise, Monte Carlo draws); the paper's run is
# deterministic.
seed: 0
