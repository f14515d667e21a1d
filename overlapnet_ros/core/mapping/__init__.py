"""
Mapping: the robust GTSAM pose graph of odometry and loop closures.

Also trajectory metrics (Umeyama alignment, ATE, RPE) and KITTI / TUM trajectory files.
"""
