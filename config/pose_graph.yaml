# Parameters of the pose_graph node (ros2 run overlapnet_ros pose_graph --ros-args
# --params-file config/pose_graph.yaml). Defaults shown; each is described by
# `ros2 param describe /pose_graph <name>`. Sigmas are in ROS order x, y, z, roll, pitch, yaw
# (metres, radians).
pose_graph:
  ros__parameters:
    # Topics and frames
    odometry_topic: /overlapnet/odometry   # nav_msgs/Odometry; pose in the odom frame
    loop_topic: /loop_closures             # std_msgs/Float64MultiArray, 48-value records
    path_topic: /pose_graph/path           # nav_msgs/Path, optimised trajectory
    pose_topic: /pose_graph/pose           # PoseWithCovarianceStamped, latest corrected pose
    # map -> odom correction (REP 105: T_map_odom = T_map_base optimised * inv(T_odom_base)),
    # always as a latched geometry_msgs/TransformStamped on this topic, and also on /tf via
    # tf2_ros where it is importable (any ROS 2 install; not the PyPI wheels) and publish_tf
    map_to_odom_topic: /pose_graph/map_to_odom
    publish_tf: true
    map_frame: map                         # frame of path and pose; parent of the correction
    odom_frame: ''                         # child frame; '' = the odometry header.frame_id
    # Output: trajectory_kitti.txt, trajectory_tum.txt, pose_graph_config.yaml; '' disables
    trajectory_out: pose_graph_out
    path_period_s: 1.0                     # 0: publish the path after every update
    path_max_poses: 2000                   # a longer path is thinned (every k-th + newest)
    diagnostics_period_s: 1.0
    heap_trim_period_s: 10.0               # give free heap pages back (malloc_trim); 0: never
    # Loop factors: robust kernel (cauchy | huber), width in loop-noise standard deviations
    robust_kernel: huber
    robust_kernel_width: 1.345
    stamp_tolerance_s: 0.05                # loop stamp to odometry node matching
    max_pending_loops: 1000                # loops waiting for their odometry
    # Outlier rejection beyond the kernel: chi-square gate, then PCM or the residual test
    outlier_rejection: true
    loop_consistency: pcm                  # pcm: largest consistent loop set; none: residual test
    pcm_window: 1000                       # PCM weighs a loop against the latest n; 0: all
    outlier_quantile: 0.999
    # What the odometry message's pose covariance is:
    #   accumulated  the pose covariance since the start, growing message by message (this
    #                package's detector, stacks that propagate it); a step's covariance is
    #                the difference of two consecutive ones
    #   increment    the covariance of the step since the previous message
    #   fixed        ignored; odometry_sigmas per step
    #   drift        ignored; the drift model below on every step
    # accumulated and increment fall back to the drift model, with one WARN, on a step whose
    # covariance is unusable: all zeros (missing), NaN / not a covariance, and in accumulated
    # mode one that does not grow (constant, as the kiss-icp ROS wrapper and many LIO stacks
    # publish, or shrinking). Set drift for such a stack to silence the warning.
    odometry_covariance: accumulated
    odometry_sigmas: [0.05, 0.05, 0.05, 0.005, 0.005, 0.005]   # fixed mode only
    # Drift model: a random walk in distance and angle, as the detector's. A step of d metres
    # turning theta radians gets variances a^2 d (x, y, z) and b^2 d + c^2 theta (roll, pitch,
    # yaw), plus min_sigma^2; the same stretch gets the same sigma at any scan rate. The
    # defaults fit KISS-ICP on KITTI-like drives, 0.5-1 % of the distance: 1-sigma after
    # 100 m straight 0.5 m along, 0.58 m across the track, 0.29 deg of heading; after 1 km
    # 1.6 m, 9.4 m, 0.92 deg. Raise them for odometry that drifts more, or the outlier gate
    # rejects its true loops.
    drift:                                 # core/geometry/drift.py, the detector's model too
      translation_m_per_sqrt_m: 0.05       # a, m per sqrt(m)
      rotation_rad_per_sqrt_m: 0.0005      # b, rad per sqrt(m)
      rotation_rad_per_sqrt_rad: 0.01      # c, rad per sqrt(rad)
    prior_sigmas: [0.001, 0.001, 0.001, 0.0001, 0.0001, 0.0001]
    min_sigma: 0.0001                      # floor on every factor's sigmas (m, rad)
    # iSAM2 relinearises a pose whose update turns it more than this, or moves it farther
    relinearize_rotation_rad: 0.02
    relinearize_translation_m: 2.0
    # A new session (another drive, a restarted odometry): its first node is tied to the last
    # by a weak link only, until loops between the sessions place it (core/mapping/sessions.py)
    session_gap_s: 30.0                    # no odometry for longer; 0: never
    session_max_speed_mps: 60.0            # a faster odometry step (a reset); 0: never
    session_link_sigmas: [30.0, 30.0, 30.0, 1.0, 1.0, 1.0]
