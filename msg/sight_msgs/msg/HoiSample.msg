# One sampled hand-object trajectory.

# The hands, right first.
HandTrajectory[] hands
ObjectTrajectory object
# Largest penetration depth of hand vertices into the object mesh over all frames, metres
# (0 without a mesh).
float32 max_penetration
