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
# "camera": a wrist pose anchored the answer (poses in the image's frame, or target_frame);
# "nominal_depth": no wrist pose was given, the right wrist starts at the origin of
# header.frame_id (camera axes), and /tf places that frame in the image's frame on the ray
# through the wrist pixel at a nominal depth: a guess, not a measurement.
string anchor
# The known (training) task the task text matched; the model was asked for this task.
string matched_task
# The match score in [0, 1]: word overlap (built-in text encoder) or cosine similarity (CLIP) of
# the task text with matched_task; 1 for the known task's exact words.
float32 task_score
