# Parameters of `sight node` (ROS 2 params-file layout). Pass with
#   sight node --params-file config/sight_node.yaml [--ros-args -p NAME:=VALUE -r FROM:=TO]
# or --ros-args --params-file F. A section applies when its key matches the node's fully
# qualified name as rclcpp matches it: /** (any node: this file works whatever -r __node:= and
# -r __ns:= say), sight_node (the default /sight_node only), /arm1/anticipator, /arm1/*;
# sections for other nodes are ignored, so one bringup file can serve several nodes.
# Every parameter is listed with its default (domain_id and loopback_only commented out: see below).
/**:
  ros__parameters:
    # --- DDS ---
    # Both default from the ROS 2 environment, as in rclcpp: domain_id from ROS_DOMAIN_ID (else 0),
    # loopback_only true when ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (Jazzy) or ROS_LOCALHOST_ONLY=1
    # (older). A value set here or with -p wins over the environment, so they are left commented out.
    # domain_id: 0               # DDS domain of the graph to join (0-232)
    # loopback_only: false       # true: all DDS traffic stays on 127.0.0.1

    # --- model ---
    checkpoint: models/default   # checkpoint directory (sight train writes one)
    database: models/default/db  # retrieval database (sight db build); "" disables retrieval and guidance

    # --- time ---
    use_sim_time: false     # true: the node's time is /clock (rosgraph_msgs/Clock), as rclcpp's; hint ages are then sim time

    # --- inputs ---
    # Topic names resolve as in rclcpp: relative ones in the node's namespace (-r __ns:=/arm1 puts
    # camera/image_raw on /arm1/camera/image_raw), ~/x under the node's name, /x stays as it is;
    # -r FROM:=TO remaps after that.
    image_topic: camera/image_raw                       # sensor_msgs/Image: rgb8, bgr8, rgba8, bgra8, mono8 (sensor-data QoS)
    image_transport: raw                                # raw | compressed: the one image topic subscribed, as image_transport
    compressed_image_topic: ""                          # sensor_msgs/CompressedImage: jpeg, png; "" = <image_topic>/compressed
    task_topic: sight/task                              # std_msgs/String, e.g. "pour kettle" (reliable)
    detections_topic: hand_detections                   # vision_msgs/Detection2DArray; bbox centre = wrist pixel; "" = off
    detection_class: ""                                 # only detections whose best class id is this one ("" = any)
    wrist_pose_topic: hand/wrist_pose                   # geometry_msgs/PoseStamped: the right wrist, in any frame TF connects to the image's; "" = off
    camera_info_topic: camera/camera_info               # sensor_msgs/CameraInfo (best effort): its K places unanchored answers on /tf; "" = off
    hint_max_age: 1.0                                   # s a detection or wrist pose stays valid for later images
    # Without detections the crop is centred on the image centre. Without a wrist pose the
    # trajectories are published in wrist_origin_frame (below) instead of the camera frame.

    # --- outputs (reliable; answers transient local, depth 1: a late subscriber gets the last one) ---
    trajectories_topic: sight/trajectories    # sight_msgs/HoiTrajectories
    markers_topic: sight/markers              # visualization_msgs/MarkerArray (hand skeletons, object mesh at keyframes)
    joint_trajectory_topic: sight/joint_trajectory  # trajectory_msgs/MultiDOFJointTrajectory of the first sample; "" = off
    paths_topic: sight/paths                  # nav_msgs/Path per body: <prefix>/right_wrist, left_wrist, object_base, object_moving; "" = off
    diagnostics_topic: /diagnostics           # diagnostic_msgs/DiagnosticArray (counters, latency, errors); absolute, as diagnostic_updater's
    wrist_origin_frame: sight_wrist_origin    # frame id when no wrist pose anchors the answer: camera optical
                                              # axes (x right, y down, z forward), origin at the right wrist's first-frame position,
                                              # published on /tf as a child of the image's frame at each answer's stamp
    nominal_wrist_depth: 0.36                 # m: /tf places that origin on the wrist pixel's ray at this depth (CameraInfo's K, else a 60 deg fov)
    target_frame: ""                          # express anchored answers in this frame (e.g. base_link) through TF; "" = the image's frame
    marker_keyframes: 6                       # keyframes drawn per answer
    output_fps: 30.0                          # Hz of the answer's frames over the paper's 6.53 s horizon (30: 196 frames),
                                              # resampled from the model's (slerp, Catmull-Rom); 0 = the model's own frames

    # --- sampling ---
    samples: 1              # K samples per image (one message carries all K)
    sampler: ddim           # ddim, or ddpm (all 1000 steps, as the paper)
    steps: 10               # DDIM steps (10: the fast path; quality per setting in README, Speed)
    eta: 0.0                # DDIM eta (0 = deterministic)
    seed: 0                 # seed of the first request; request n uses seed + n
    cfg_scale: 0.0          # classifier-free guidance scale; 0 = the checkpoint's
    guidance: true          # penetration guidance with the retrieved mesh
    guidance_scale: 7.0     # the paper's 7
    guidance_start: 0.1     # fraction of steps before guidance starts (the paper: 100 of 1000)
    guidance_target: x0     # where the gradient applies: x0 (predicted clean sample) or mean (posterior mean)
    guidance_exact: false   # exact inside tests (parry3d) instead of the signed-distance grids; slower
    two_hands: false        # generate the left hand too

    # --- hostile input (what a peer may send; docs/reliability.md) ---
    max_image_pixels: 12582912   # largest image, width x height (4096 x 3072); compressed images are sized by
                                 # their header before decoding, and larger ones refused (counted in diagnostics)
    max_task_chars: 256          # longest task text; longer tasks are refused (the previous task stays)
    max_wrist_distance: 10.0     # m; wrist poses farther than this from their frame's origin or the camera, non-finite,
                                 # or in a frame TF does not connect to the image's are refused
    task_match_threshold: -1.0   # score in [0, 1] a task text needs to match a known (training) task; below it the
                                 # task is refused (logged, counted as unknown_tasks) and the previous one kept.
                                 # Negative = the text encoder's default: 0.75 word overlap (built-in), 0.9 cosine (CLIP)

    # --- hand model ---
    mano: ""                # MANO directory (MANO_RIGHT.pkl + MANO_LEFT.pkl) or one model file for the
                            # joints, markers and guidance; "" = the built-in hand. Must match the
                            # checkpoint's hand model (docs/mano.md), else the node refuses to start
