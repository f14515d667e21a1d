"""
The ``internal`` odometry source: KISS-ICP on the scans, eq. 13 increment covariances.

Eq. 13 describes the registration noise only (millimetres per scan on KITTI), not
KISS-ICP's drift (~0.5 % of the distance), so every increment also gets the drift model
(drift.py).
"""

import numpy as np
from overlapnet_ros.core.detection.odometry.config import OdometryConfig
from overlapnet_ros.core.detection.odometry.drift import DriftModel
from overlapnet_ros.core.detection.odometry.estimate import OdometryEstimate, OdometryRejected
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.covariance import chain_increment, covariance_ros
from overlapnet_ros.core.images.projection import squared_norms


# Step sigmas (x y z m, roll pitch yaw rad) of a reset: where the new map starts is unknown.
RESET_SIGMAS = (5.0, 5.0, 5.0, 1.0, 1.0, 1.0)


class KissOdometry:
    """
    KISS-ICP odometry that also estimates each increment's covariance (eq. 13).

    The registration loop is KISS-ICP's own (deskew, double voxelisation, adaptive
    threshold, point-to-point ICP with a Geman-McClure kernel against the local voxel map);
    after ICP, the registered points are matched to the map (a k-d tree of its points, ~12 ms
    for 100 k points, so rebuilt every few scans: ``map_tree_every``) to get the final
    correspondences.
    """

    def __init__(self, config: OdometryConfig | None = None):
        from kiss_icp.config import load_config
        from kiss_icp.preprocess import get_preprocessor
        from kiss_icp.registration import get_registration
        self.config = config or OdometryConfig()
        c = self.config.internal
        kiss = load_config(None)
        kiss.data.max_range, kiss.data.min_range, kiss.data.deskew = (
            c.max_range_m, c.min_range_m, c.deskew)
        kiss.mapping.voxel_size = c.voxel_size_m or c.max_range_m / 100.0
        kiss.mapping.max_points_per_voxel = c.max_points_per_voxel
        kiss.registration.max_num_iterations = c.max_iterations
        kiss.registration.convergence_criterion = c.convergence_criterion
        kiss.registration.max_num_threads = c.max_threads
        kiss.adaptive_threshold.initial_threshold = c.initial_threshold_m
        kiss.adaptive_threshold.min_motion_th = c.min_motion_m
        self.kiss_config = kiss
        self._preprocessor = get_preprocessor(kiss)
        self._registration = get_registration(kiss)
        self._new_map()
        self._drift = DriftModel(self.config)
        self.last_pose = np.eye(4)
        self._last_delta = np.eye(4)
        self._cumulative = np.zeros((6, 6))
        self._last_stamp = -np.inf
        self._last_period = 0.0  # seconds the last increment took
        self.rejected_in_a_row, self.resets = 0, 0

    def _new_map(self):
        """Start an empty local map and a fresh adaptive threshold (at start, on a reset)."""
        from kiss_icp.mapping import get_voxel_hash_map
        from kiss_icp.threshold import get_threshold_estimator
        self._map = get_voxel_hash_map(self.kiss_config)
        self._threshold = get_threshold_estimator(self.kiss_config)
        self._tree, self._tree_age = None, 0  # of the map's points: eq. 13, inlier fraction

    def update(self, points_xyz: np.ndarray, stamp: float,
               point_times: np.ndarray | None = None) -> OdometryEstimate:
        """
        Register one scan: (N, 3+) points in the sensor frame (metres), stamp in seconds.

        point_times: (N,) per-point times in [0, 1] for deskewing (config.deskew). Returns
        the estimate; the first scan defines the odometry origin (zero covariance). A
        registration with implausible motion for its time step or too few points near the map
        (noise, a cloud from elsewhere) returns OdometryRejected and changes nothing; the
        ``reset_after``-th such scan in a row starts a new map at the last good pose instead.
        """
        from kiss_icp.voxelization import voxel_down_sample
        points = np.ascontiguousarray(np.asarray(points_xyz)[:, :3], dtype=np.float64)
        times = np.zeros(len(points)) if point_times is None else np.asarray(point_times, float)
        motion = self._predicted_motion(float(stamp))
        frame = (self._preprocessor.preprocess(points, times, motion)
                 if self.kiss_config.data.deskew else self._crop(points))
        voxel = self.kiss_config.mapping.voxel_size
        frame_down = voxel_down_sample(frame, voxel * 0.5)
        source = voxel_down_sample(frame_down, voxel * 1.5)
        sigma = self._threshold.get_threshold()
        guess = self.last_pose @ motion
        if self._map.empty():  # the first scan is the origin: zero covariance
            pose, increment_cov = guess, np.zeros((6, 6))
        else:
            pose = self._registration.align_points_to_map(
                points=source, voxel_map=self._map, initial_guess=guess,
                max_correspondance_distance=3.0 * sigma, kernel=sigma)
            map_points, tree = self._map_tree()
            moved = source @ pose[:3, :3].T + pose[:3, 3]
            dist, index = tree.query(moved, distance_upper_bound=3.0 * sigma)
            ok = np.isfinite(dist)
            near = float(np.mean(dist < sigma)) if len(dist) else 0.0
            doubt = self._doubt(lie.inverse(self.last_pose) @ pose, stamp, near, sigma)
            if doubt and self.rejected_in_a_row + 1 < self.config.internal.reset_after:
                self.rejected_in_a_row += 1  # nothing changes: the next scan registers
                return OdometryRejected(float(stamp), doubt)  # from the last good pose
            if doubt:  # lost for good (kidnapped, a bag looped): a new map from here on
                return self._reset(frame_down, float(stamp))
            increment_cov = (self._increment_covariance(moved, map_points, index, ok, pose,
                                                        sigma)
                             + self._drift.covariance(lie.inverse(self.last_pose) @ pose))
        self.rejected_in_a_row = 0
        increment = lie.inverse(self.last_pose) @ pose
        self._threshold.update_model_deviation(np.linalg.inv(guess) @ pose)
        self._map.update(frame_down, pose)
        self._last_period = float(stamp) - self._last_stamp if np.isfinite(self._last_stamp) \
            else 0.0
        self._last_delta, self.last_pose, self._last_stamp = increment, pose, float(stamp)
        self._cumulative = chain_increment(self._cumulative, pose, increment_cov)
        return OdometryEstimate(float(stamp), pose, increment, increment_cov,
                                self._cumulative.copy())

    def _crop(self, points: np.ndarray) -> np.ndarray:
        """KISS-ICP's range crop without deskew, in numpy (its copy in and out is 10 ms)."""
        data = self.kiss_config.data
        distance = np.sqrt(squared_norms(points))
        return np.compress((distance < data.max_range) & (distance > data.min_range), points,
                           axis=0)

    def _map_tree(self):
        """
        Return the map's points and their k-d tree, rebuilt every ``map_tree_every`` scans.

        In between, the last one: the map as it was up to that many scans ago, which covers
        all of a scan but its newest edge (the tree is 12 ms of a 50-60 ms registration).
        """
        from scipy.spatial import cKDTree
        if self._tree is None or self._tree_age >= self.config.internal.map_tree_every:
            points = self._map.point_cloud()
            self._tree = (points, cKDTree(points, leafsize=32, balanced_tree=False,
                                          compact_nodes=False))
            self._tree_age = 0
        self._tree_age += 1
        return self._tree

    def _predicted_motion(self, stamp: float) -> np.ndarray:
        """
        KISS-ICP's constant-velocity guess, constant in time rather than per scan.

        The last increment, scaled to the time since the last registered scan: after scans
        were dropped (or rejected) the guess covers the whole gap, so that the registration
        starts near the answer instead of one scan's motion short of it (which made each
        later registration slower, and the next drop likelier).
        """
        if self._last_period <= 0 or not np.isfinite(self._last_stamp):
            return self._last_delta
        ratio = float(np.clip((stamp - self._last_stamp) / self._last_period, 0.0, 10.0))
        if abs(ratio - 1.0) < 0.05:  # a regular scan: KISS-ICP's own guess
            return self._last_delta
        return lie.exp(ratio * lie.log(self._last_delta))

    def _reset(self, frame_down, stamp: float) -> OdometryEstimate:
        """Start a new map at the last good pose; the step gets RESET_SIGMAS of uncertainty."""
        self._new_map()
        self._map.update(frame_down, self.last_pose)
        self._last_delta, self._last_stamp = np.eye(4), stamp
        self.rejected_in_a_row, self.resets = 0, self.resets + 1
        increment_cov = np.diag(np.square(RESET_SIGMAS))
        self._cumulative = chain_increment(self._cumulative, self.last_pose, increment_cov)
        return OdometryEstimate(stamp, self.last_pose.copy(), np.eye(4), increment_cov,
                                self._cumulative.copy(), reset=True)

    def _doubt(self, increment, stamp, inlier_fraction, sigma_m) -> str | None:
        """Why a registration is not to be trusted (implausible motion, few inliers), or None."""
        c = self.config.internal
        dt = max(float(stamp) - self._last_stamp, 0.05)  # at most 20 Hz worth of motion
        speed = float(np.linalg.norm(increment[:3, 3])) / dt
        cos = np.clip((np.trace(increment[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        turn = np.degrees(np.arccos(cos)) / dt
        if speed > c.max_speed_mps:
            return f'{speed:.0f} m/s since the last scan (max_speed_mps {c.max_speed_mps:g})'
        if turn > c.max_turn_rate_dps:
            return f'{turn:.0f} deg/s since the last scan (max_turn_rate_dps ' \
                   f'{c.max_turn_rate_dps:g})'
        if inlier_fraction < c.min_inlier_fraction:
            return f'{100 * inlier_fraction:.0f} % of its points within {sigma_m:.2f} m of the ' \
                   f'map (min_inlier_fraction {c.min_inlier_fraction:g})'
        return None

    def _increment_covariance(self, moved, map_points, index, ok, pose, sigma):
        """Eq. 13 of the final correspondences, scaled, in frame i (zero if too few)."""
        if ok.sum() < 10:  # too few matches to estimate anything: the drift model alone
            return np.zeros((6, 6))
        cov = covariance_ros(moved[ok], map_points[index[ok]], pose, kernel=sigma)
        # The map is fixed during ICP, so this is the increment's uncertainty, in frame i.
        return self.config.covariance_scale * lie.ros_to_body(cov, pose)
