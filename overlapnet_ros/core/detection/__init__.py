"""
Detection: the online loop-closure pipeline that the ``detector`` node runs, ROS-free.

Odometry with covariance, feature cache, Mahalanobis gate, yaw-seeded ICP, the loop record,
and the bounded queue + worker thread that hands scans from intake to the search.
"""
