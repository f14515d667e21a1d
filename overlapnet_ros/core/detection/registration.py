"""
The registration stages of a loop verification (verification.py), coarse to fine.

The live query's side (``QueryMap``: its cropped, voxelised points, their k-d tree, the
occupancy grid and each stage's map) is built once per query scan and shared by the
verification of each of its candidates. First an x-y translation search at the seeded yaw
(voxel-occupancy agreement on a grid), because loop pairs can be metres apart along a road,
where ICP from a zero translation slides too slowly; then per stage either kiss-icp
(point-to-point, Geman-McClure kernel, voxel-hash map) or small_gicp (VGICP over Gaussian
voxels). Each returns the (4, 4) pose of the source (the stored candidate) in the target's
(the live query's) frame. A followed loop's close guess needs the finest stage alone:
``small_gicp_refine`` turns it round (the query's sparse points to the candidate's Gaussian
voxels), which spares the query's 10-neighbour covariances and voxel map.
"""

import os

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.images.projection import squared_norms


def within_range(xyz: np.ndarray, max_range_m: float) -> np.ndarray:
    """Return the (N, 3) points no farther than ``max_range_m`` from the sensor."""
    # np.compress: a boolean row mask took 1.8 ms more for a 124k-point cloud
    return np.compress(squared_norms(xyz) <= max_range_m ** 2, xyz, axis=0)


class QueryMap:
    """
    The target of every verification of one query scan, each part built on first use.

    points: (N, 3) float64, the scan within ``max_range_m``, one point per
    ``query_voxel_m`` voxel (the map ICP aligns to and the reference of the fitness).
    """

    def __init__(self, query_points, config):
        c = self.config = config
        self.threads = c.max_threads or cores()
        xyz = within_range(np.asarray(query_points)[:, :3].astype(np.float64), c.max_range_m)
        # One library per backend: libgomp's idle threads (small_gicp) spinning beside
        # kiss-icp's TBB ones cost the kiss_icp backend a third of its time.
        self.gicp = c.backend == 'small_gicp'
        if self.gicp:
            import small_gicp
            self.cloud = small_gicp.voxelgrid_sampling(xyz, c.query_voxel_m,
                                                       num_threads=self.threads)
            self.points = np.ascontiguousarray(self.cloud.points()[:, :3])
        else:
            from kiss_icp.voxelization import voxel_down_sample
            self.points = voxel_down_sample(xyz, c.query_voxel_m)
        self._tree = self._grid = None
        self._maps, self._covariances = {}, False

    def __len__(self) -> int:
        return len(self.points)

    def nearest(self, points: np.ndarray):
        """(distance, index) of the nearest of ``points`` to each of the (M, 3) points."""
        if self.gicp:
            index, sq = self.tree.batch_nearest_neighbor_search(points,
                                                                num_threads=self.threads)
            return np.sqrt(np.asarray(sq)), np.asarray(index, dtype=np.int64)
        if self._tree is None:
            from scipy.spatial import cKDTree
            self._tree = cKDTree(self.points, leafsize=32, balanced_tree=False,
                                 compact_nodes=False)
        return self._tree.query(points, workers=self.threads)

    @property
    def tree(self):
        """small_gicp's k-d tree of ``points`` (backend small_gicp)."""
        if self._tree is None:
            import small_gicp
            self._tree = small_gicp.KdTree(self.cloud, num_threads=self.threads)
        return self._tree

    def gaussian_map(self, voxel: float):
        """small_gicp's Gaussian voxel map of the points (10-neighbour covariances)."""
        if ('gicp', voxel) not in self._maps:
            import small_gicp
            if not self._covariances:
                small_gicp.estimate_covariances(self.cloud, self.tree, num_neighbors=10,
                                                num_threads=self.threads)
                self._covariances = True
            voxel_map = small_gicp.GaussianVoxelMap(voxel)
            voxel_map.insert(self.cloud)
            self._maps['gicp', voxel] = voxel_map
        return self._maps['gicp', voxel]

    def hash_map(self, voxel: float):
        """kiss-icp's voxel-hash map of the points, at half ``voxel``."""
        if ('kiss', voxel) not in self._maps:
            from kiss_icp.mapping import VoxelHashMap
            from kiss_icp.voxelization import voxel_down_sample
            voxel_map = VoxelHashMap(voxel, self.config.max_range_m * 2.0, 20)
            voxel_map.add_points(voxel_down_sample(self.points, 0.5 * voxel))
            self._maps['kiss', voxel] = voxel_map
        return self._maps['kiss', voxel]

    def occupancy(self):
        """
        (occupied, origin, pad): a boolean grid of ``translation_step_m`` cells.

        The grid spans the points plus ``pad`` = 2 x the search's steps on each side in x
        and y, so every shift of the search indexes inside it.
        """
        if self._grid is None:
            c = self.config
            pad = 2 * int(np.floor(c.translation_search_m / c.translation_step_m))
            origin = np.floor(self.points.min(0) / c.translation_step_m).astype(np.int64)
            origin[:2] -= pad
            index = np.floor(self.points / c.translation_step_m).astype(np.int64) - origin
            occupied = np.zeros(index.max(0) + 1 + [pad, pad, 0], dtype=bool)
            occupied[tuple(index.T)] = True
            self._grid = occupied, origin, pad
        return self._grid


def translation_search(source, target: QueryMap, guess, config):
    """
    Shift ``guess`` by the x-y grid step whose source cells best agree with the target's.

    Returns (the shifted (4, 4) guess, its agreement: the source points on occupied cells).
    """
    from kiss_icp.voxelization import voxel_down_sample
    cell = config.translation_step_m
    occupied, origin, pad = target.occupancy()
    steps, dims = pad // 2, np.array(occupied.shape)
    # Coarse source points, about one per two cells, keep the look-ups at ~1e5.
    source = voxel_down_sample(source, 2.0 * cell) @ guess[:3, :3].T + guess[:3, 3]
    index = np.floor(source / cell).astype(np.int64) - origin
    # Only points some shift brings onto the target's cells (the grid less its pad) count;
    # every shift of those stays inside the grid.
    useful = np.all((index >= [steps, steps, 0]) & (index < dims - [steps, steps, 0]), axis=1)
    flat = np.ravel_multi_index(tuple(index[useful].T), dims)
    offsets = np.arange(-steps, steps + 1)
    stride_x, stride_y = dims[1] * dims[2], dims[2]
    shifted = (flat[None, None, :] + (stride_x * offsets)[:, None, None]
               + (stride_y * offsets)[None, :, None])
    score = occupied.ravel()[shifted].sum(-1)
    bx, by = np.unravel_index(int(score.argmax()), score.shape)
    best = guess.copy()
    best[:2, 3] += cell * np.array([offsets[bx], offsets[by]], dtype=np.float64)
    return best, int(score[bx, by])


def kiss_icp_stages(registration, source, target: QueryMap, guess, config,
                    fine_only: bool = False):
    """Run kiss-icp's point-to-point ICP per stage, coarse to fine (or the finest alone)."""
    from kiss_icp.voxelization import voxel_down_sample
    pose, first = guess, len(config.stage_voxels_m) - 1 if fine_only else 0
    for voxel, max_corr, kernel in zip(config.stage_voxels_m[first:],
                                       config.stage_max_correspondence_m[first:],
                                       config.stage_kernels[first:]):
        moving = voxel_down_sample(source, 1.5 * voxel)
        pose = registration.align_points_to_map(moving, target.hash_map(voxel), pose,
                                                max_corr, kernel)
    return pose


def small_gicp_stages(source, target: QueryMap, guess, config):
    """
    Run the stages with small_gicp's VGICP.

    The target's point covariances (10 neighbours) go into Gaussian voxels of each
    stage's size; the source's points are taken at 1.5 x the finest stage voxel.
    """
    import small_gicp
    source_cloud, _ = small_gicp.preprocess_points(
        source, downsampling_resolution=1.5 * config.stage_voxels_m[-1],
        num_threads=target.threads)
    pose = guess
    for voxel in config.stage_voxels_m:
        pose = small_gicp.align(target.gaussian_map(voxel), source_cloud,
                                init_T_target_source=pose, num_threads=target.threads,
                                max_iterations=config.gicp_max_iterations).T_target_source
    return pose


def small_gicp_refine(candidate, query: QueryMap, guess, config):
    """
    Run the finest VGICP stage from a close guess, the query moving onto the candidate.

    The query's points at 1.5 x the finest voxel (with covariances) against a Gaussian voxel
    map of the stored candidate's points: on the 44 true pairs of the verification
    benchmark's seed-3 set, from 0.1 m / 0.5 deg off, 26 vs 40 ms for the candidate moving
    onto the query, error p50 6 vs 3 mm (max 15 vs 9 mm). Returns, as the stages do, the
    candidate's pose in the query's frame.
    """
    import small_gicp
    voxel, threads = config.stage_voxels_m[-1], query.threads
    moving, _ = small_gicp.preprocess_points(query.points, downsampling_resolution=1.5 * voxel,
                                             num_threads=threads)
    fixed = small_gicp.PointCloud(np.ascontiguousarray(candidate[:, :3], dtype=np.float64))
    small_gicp.estimate_covariances(fixed, small_gicp.KdTree(fixed, num_threads=threads),
                                    num_neighbors=10, num_threads=threads)
    voxel_map = small_gicp.GaussianVoxelMap(voxel)
    voxel_map.insert(fixed)
    result = small_gicp.align(voxel_map, moving, init_T_target_source=lie.inverse(guess),
                              num_threads=threads, max_iterations=config.gicp_max_iterations)
    return lie.inverse(result.T_target_source)


def cores() -> int:
    """Count the cores this process may run on."""
    return len(os.sched_getaffinity(0))
