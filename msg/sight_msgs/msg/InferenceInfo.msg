# How one request was answered.

# "ddim" or "ddpm".
string sampler
# Denoising steps taken.
uint32 steps
# Classifier-free guidance scale.
float32 cfg_scale
# Mesh that guided the samples away from interpenetration: "retrieved" or "none".
string guidance
# Penetration guidance scale (the paper's 7).
float32 guidance_scale
# Seconds from receiving the image to publishing this message.
float32 latency
# Images superseded by newer ones before inference could take them, since the node started.
uint64 dropped_images
# "camera": poses are in the camera frame, anchored by a wrist pose; "wrist_origin": the right
# wrist starts at the origin of header.frame_id with camera axes (no wrist pose was given).
string anchor
