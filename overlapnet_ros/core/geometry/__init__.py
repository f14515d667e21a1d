"""
Geometry: rigid poses, the SE(3) Lie algebra and pose covariances (paper eq. 13-16).

Shared by every other part of the core; it imports nothing else from the package.
"""
