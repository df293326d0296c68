# One hand over the F frames of a trajectory. Every pose is in the parent message's header.frame_id.

# "right" or "left".
string side
# F poses: the wrist joint's position (metres) and the hand's global orientation.
geometry_msgs/Pose[] wrist
# F x 15, frame-major ([f * 15 + j]): rotation of MANO joint j+1 relative to its parent joint.
# MANO order: index 1-3, middle 1-3, pinky 1-3, ring 1-3, thumb 1-3.
geometry_msgs/Quaternion[] joint_rotations
# F x 21, frame-major ([f * 21 + k]): joint positions in OpenPose order (wrist, thumb 1-4, index 1-4,
# middle 1-4, ring 1-4, pinky 1-4), metres.
geometry_msgs/Point[] joints
# MANO shape coefficients (10; zeros for the built-in hand).
float32[] betas
