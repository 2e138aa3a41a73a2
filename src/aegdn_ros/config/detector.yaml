# Parameters of the AE-GDN grasp detector (aegdn_ros detector); the values are the node's defaults.
# Use: ros2 run aegdn_ros detector --ros-args --params-file <this file> [-p name:=value ...]
# Descriptions, ranges and frames: src/aegdn_ros/README.md (or `ros2 param describe /detector <name>`).
/**:
  ros__parameters:
    # Network (read-only: set at start-up)
    model: "aegdn"              # aegdn | grconvnet | ggcnn | blob | random: what predicts the grasps
    weights: ""                 # the model's weights; empty = AE-GDN's shipped / GR-ConvNet's peer weights (ggcnn needs one)
    modality: ""                # depth | rgb | rgbd; empty = the checkpoint's (AE-GDN only)
    device: "cpu"               # cpu | cuda | cuda:N
    inference_threads: 0        # CPU threads of the forward; 0 = one per core (torch's default)
    backend: "auto"             # auto (fastest agreeing path, measured once per CPU/torch/weights and cached) | eager | folded | fused | compiled
    precision: "auto"           # auto | fp32 | bf16 (AMX / AVX512-BF16 CPUs)
    input_size: 0               # px, multiple of 12; 0 = the checkpoint's (AE-GDN only)
    symmetry: "none"            # none (one pass, default) | rotations (4 passes) | dihedral (8): maps averaged over turned copies
    # Where to look and which grasps to keep
    crop_size: 0                # px square centre crop; 0 = the largest that fits
    crop_offset: [0, 0]         # px [dx, dy]
    roi: [0, 0, 0, 0]           # px [x, y, width, height]; width or height 0 = none
    input_scale: "metric"       # metric (crop side from fx and the scene's depth) | crop (the weights' pixel crop)
    depth_radius: 5             # px half-window for the median grasp depth
    quality_threshold: 0.21
    max_grasps: 5
    min_peak_distance: 20       # network px
    ignore_border: 0            # network px along each edge of the quality map where no grasp is taken
    collision_check: "off"      # off | reject | downweight: finger pads tested against the depth image
    require_support: false      # reject grasps with nothing above the table between the fingers
    fit_opening: true           # centre and open each grasp on the object's extent in the depth image
    fit_max_turn: 45.0          # deg the fit may turn a grasp's closing axis to the object's narrowest side
    fit_max_slide: 0.0          # m the fit may slide a grasp along its jaws into a waist (0: off)
    # Inputs
    sync_slop: 0.03             # s between paired colour and depth stamps
    qos_depth: 5                # read-only
    qos_reliability: "best_effort"  # best_effort | reliable (read-only)
    publish_debug_image: false
    # Camera pose (SPEC section 7)
    pose_source: "tf"           # tf | hand_pose | fixed (read-only)
    camera_frame: ""            # tf: the optical frame to look up; "" = the colour image's frame_id
    tf_timeout: 0.1             # s a frame waits for a transform at its stamp
    tf_buffer: 10.0             # s of transform history (read-only)
    publish_grasp_frames: false # grasps also as TF frames grasp_0, grasp_1, ... under base_frame
    hand_camera_transform: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]   # hand_pose: hand -> optical, [x y z qx qy qz qw]
    base_camera_transform: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]   # fixed camera: optical frame in base_frame
    base_frame: "base_link"
    hand_pose_tolerance: 0.05   # s
    hand_pose_wait: 0.1         # s a frame waits for a hand pose at or after its stamp
    # Reporting
    diagnostic_period: 1.0      # s (read-only)
    error_log_period: 5.0       # s per kind of problem
