"""
Mapping: the robust GTSAM pose graph of odometry and loop closures.

``pose_graph`` (PoseGraph), ``config`` (PoseGraphConfig), ``outliers`` (the chi-square gate
and residual test), ``gtsam_tangent`` (GTSAM's Pose3 tangent over geometry/lie.py); also
``trajectory``: metrics (Umeyama alignment, ATE, RPE) and KITTI / TUM trajectory files.
"""
