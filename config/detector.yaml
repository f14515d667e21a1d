# Parameters of the detector node (ros2 run overlapnet_ros detector --ros-args
# --params-file config/detector.yaml). Defaults shown; each is described by
# `ros2 param describe /detector <name>`. Short names (exclude_recent, gate, top_k, ...) are
# the selector's settings; dotted names mirror DetectorConfig's sections. An empty string or
# 0 stands for "none" where the core setting is optional (weights, persistence_dir,
# max_candidates, cache.max_entries, cache.max_bytes, odometry.internal.voxel_size_m).
detector:
  ros__parameters:
    # Topics, frames, QoS
    cloud_topic: /points                 # sensor_msgs/PointCloud2 in
    cloud_reliability: best_effort       # best_effort (sensor-data QoS) | reliable
    cloud_depth: 20                      # clouds DDS holds while the intake is busy
    odometry_topic: /odometry            # nav_msgs/Odometry in, when odometry_source: topic
    odometry_out_topic: /overlapnet/odometry   # nav_msgs/Odometry out, when internal
    loop_topic: /loop_closures           # std_msgs/Float64MultiArray, 48-value records
    markers_topic: /loop_closures/markers  # visualization_msgs/MarkerArray for RViz
    lio_sam_topic: ''                    # e.g. lio_loop/loop_closure_detection; '': off
    frame_id: odom                       # frame of markers and odometry out
    # Intake embeds; the odometry thread tracks every scan in order (and caches it); the
    # search thread takes tracked scans from a bounded queue and may shed load
    odometry_queue_size: 100             # embedded scans waiting for the odometry
    queue_size: 5                        # tracked scans waiting for the search
    search_yield_backlog: 30             # while this many wait for the odometry, only the
                                         # followed loop is tried, no full search (0: never)
    drop_policy: drop_oldest             # drop_oldest | drop_newest (counted on /diagnostics)
    odometry_wait_s: 0.5                 # topic source: wait this long for odometry at a scan
    min_points: 100                      # clouds with fewer valid points are skipped
    max_points: 2000000                  # clouds claiming more are skipped before decoding
    diagnostics_period_s: 1.0
    heap_trim_period_s: 10.0             # free heap pages back (malloc_trim), odometry thread; 0: never
    label_encoding: semantic_kitti       # all_cues model: the label field holds SemanticKITTI
                                         # ids (lower 16 bits) | class (indices 0-19)
    # Model and compute
    weights: ''                          # '': overlapnet_ros/models/default.pt (geometric);
                                         # all_cues: + semantics, intensity; or a .pt path
    device: cpu                          # cpu | cuda
    threads: 1                           # torch threads per call; 0: torch's default
    blas_threads: 1                      # numpy BLAS threads (idle ones spin beside the ICP); 0: default
    head_batch: 32                       # candidates per head call
    verify_top: 2                        # ranked candidates tried with ICP
    persistence_dir: ''                  # atomic checkpoints of the cache here; '': off
    checkpoint_every_scans: 200          # ... after this many searched scans (0: at exit only)
    checkpoint_every_s: 60.0             # ... or this many seconds with new scans (0: off)
    max_stamp_jump_s: 600.0              # a later stamp waits for 3 in a row (clock glitch)
    # Candidate selection (paper Sec. III-D, IV)
    odometry_source: internal            # internal (KISS-ICP) | topic | none
    exclude_recent: 100                  # scans before the query that are never candidates
    gate: position                       # position (3 dof, any heading) | se3 (eq. 16) | none
    gate_probability: 0.997              # true matches kept: radius = chi-square quantile
    place_radius_m: 7.5                  # scans this far apart count as the same place
    max_candidates: 0                    # at most this many gated candidates; 0: all
    descriptor_top_k: 25                 # ... of those, the descriptor's top k to the heads
    descriptor_weight: 0.5               # rank by overlap + this x descriptor cosine (0: overlap)
    mode: cov_nearest_of_top_k           # cov_nearest_of_top_k | best_overlap
    top_k: 10
    min_overlap: 0.3                     # predicted overlap a loop needs
    projection:                          # range image (must match the model)
      height: 64
      width: 900
      fov_up_deg: 3.0
      fov_down_deg: -25.0
      max_range_m: 50.0
      min_range_m: 0.0
    odometry:
      internal:                          # KISS-ICP
        max_range_m: 100.0
        min_range_m: 0.0
        voxel_size_m: 0.0                # 0: max_range_m / 100
        max_points_per_voxel: 20
        deskew: false                    # uses the cloud's per-point time field
        max_iterations: 500
        convergence_criterion: 0.002     # KISS-ICP's own: 0.0001 (~1.7x the CPU)
        max_threads: 0                   # 0: all cores
        initial_threshold_m: 2.0
        min_motion_m: 0.1
        max_speed_mps: 60.0              # a registration implying more is rejected ...
        max_turn_rate_dps: 360.0         # ... or more turn rate ...
        min_inlier_fraction: 0.5         # ... or fewer points within sigma of the map
        reset_after: 10                  # rejections in a row that start a new map
        map_tree_every: 5                # k-d tree of the map for eq. 13: rebuilt every 5 scans
        worker_process: true             # KISS-ICP in a child process (frees the GIL)
      topic:                             # odometry_source: topic
        stamp_tolerance_s: 0.05
        interpolate: true
        covariance: accumulated          # accumulated | increment | drift (unusable: drift)
        max_messages: 10000
      drift:                             # added to every increment: random walk per m / rad
        translation_m_per_sqrt_m: 0.05   # sigma 0.5 m after 100 m
        rotation_rad_per_sqrt_m: 0.0005  # 0.29 deg after 100 m
        rotation_rad_per_sqrt_rad: 0.01  # 0.72 deg per 90 deg turn
      covariance_scale: 1.0
      min_increment_sigmas: [0.0001, 0.0001, 0.0001, 0.00001, 0.00001, 0.00001]  # per scan
    cache:                               # ~97 kB a cached KITTI 00 scan, with its cloud
      initial_capacity: 256
      feature_storage: uint8             # uint8 (per-column codes) | float16
      max_entries: 0                     # 0: unbounded
      max_bytes: 1000000000              # embeddings + stored clouds; 0: unbounded
      when_full: drop_oldest             # drop_oldest | refuse
      keyframe_distance_m: 1.0           # cache a scan when it moved 1 m ...
      keyframe_angle_deg: 10.0           # ... or turned 10 deg since the last cached one
    verification:                        # yaw-seeded ICP
      max_range_m: 100.0
      backend: small_gicp                # small_gicp (VGICP) | kiss_icp (point-to-point)
      worker_process: true               # the ICP in a child process (frees the GIL)
      process_niceness: 5                # ... that yields the CPU to odometry and intake
      candidate_voxel_m: 0.75            # stored clouds: 1.5 x the finest stage voxel
      candidate_dtype: float16           # float16 | float32
      query_voxel_m: 0.25
      translation_search_m: 10.0
      translation_step_m: 1.0
      retry_yaw_offsets_deg: [180.0, 90.0, -90.0]  # a rejection is retried from these yaws
      retry_registrations: 1             # ... the best of them by the translation search
      stage_voxels_m: [1.0, 0.5]
      stage_max_correspondence_m: [3.0, 1.0]  # kiss_icp
      stage_kernels: [1.0, 0.3]          # kiss_icp; the last also weighs eq. 13
      max_iterations: 100                # per stage, kiss_icp
      gicp_max_iterations: 30            # per stage, small_gicp
      convergence_criterion: 0.0001
      max_threads: 0                     # 0: all cores
      inlier_distance_m: 0.5
      min_fitness: 0.5
      max_rmse_m: 0.25
      min_sigmas: [0.05, 0.05, 0.05, 0.005, 0.005, 0.005]
    tracking:                            # follow the last verified loop with the odometry
      enabled: true                      # false: every scan gets the full search (the paper)
      max_gap_scans: 30                  # at most 30 scans after the loop
      max_offset_m: 5.0                  # the predicted keyframe at most 5 m off
