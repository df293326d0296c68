# The K sampled hand-object trajectories that answer one image and task.

# stamp: the source image's; frame_id: the frame of every pose below (the camera's optical frame,
# x right, y down, z forward, unless info.anchor says "wrist_origin").
std_msgs/Header header
# The task text, e.g. "pour kettle".
string task
# Time between consecutive frames.
builtin_interfaces/Duration frame_period
# Frames per sample (F).
uint32 frames
# The K samples.
HoiSample[] samples
InferenceInfo info
