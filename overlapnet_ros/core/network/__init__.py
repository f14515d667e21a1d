"""
Network: OverlapNet's legs, delta and correlation heads, fast inference and checkpoints.

Also the authors' Keras weights and the one convention from yaw bins to degrees.
"""
