# The paper's three-leg parallel macro-micro manipulator, described for
# mami_drake.mechanisms.generic.DrakeMechanism (Drake's own kinematics and dynamics).
# Load with DrakeMechanism.from_yaml("models/mami_parallel.mechanism.yaml").

# A short name for reports and plots.
name: parallel

# The model file (SDF or URDF), relative to this file's folder. Its zero configuration is
# the assembled home pose; legs 2 and 3 are closed by <drake:ball_constraint> elements.
model: mami_parallel.sdf

# The large (macro) actuated joints, in phi_l's order: the paper's phi_1, phi_3, phi_5.
macro_joints: [leg1_large_joint, leg2_large_joint, leg3_large_joint]

# The small (micro) actuated joints, in phi_s's order: the paper's phi_2, phi_4, phi_6.
micro_joints: [leg1_small_joint, leg2_small_joint, leg3_small_joint]

# phi_s0, the small joints' nominal angles [rad], one per micro joint (the virtual end
# effector u_hat = f(phi_l, phi_s0) of Eq. 13 holds them there).
micro_nominal: [0.0, 0.0, 0.0]

# The frame whose origin (x, y) and yaw theta (from its yaw at phi0) are the task
# coordinates u: the plate frame, at the plate's centroid.
end_effector_frame: plate

# The body whose mass is the payload mass m (I* and N are affine in it): the plate.
payload_body: plate
