# The held object over the F frames. Every pose is in the parent message's header.frame_id.

# F poses of the base part (the whole object when rigid).
geometry_msgs/Pose[] base
# F poses of the moving part of an articulated object (laptop lid, stapler arm); empty when rigid.
geometry_msgs/Pose[] moving
# Instance id of the retrieved mesh ("" without retrieval).
string mesh_id
# URI of the retrieved mesh, e.g. file:///.../mesh.obj ("" without retrieval).
string mesh_uri
# Category of the retrieved mesh ("" without retrieval).
string category
# Cosine similarity between the input crop's feature and the retrieved entry's (0 without retrieval).
float32 retrieval_score
