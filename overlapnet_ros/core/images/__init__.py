"""
Images: PointCloud2 decoding, range / normal / intensity images (eq. 1), input channels.

Also the ground-truth overlap and yaw of scan pairs (eq. 3), which reprojects into images.
"""
