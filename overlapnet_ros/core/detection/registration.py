"""
The registration stages of a loop verification (verification.py), coarse to fine.

First an x-y translation search at the seeded yaw (voxel-occupancy agreement on a grid),
because loop pairs can be metres apart along a road, where ICP from a zero translation
slides too slowly; then per stage either kiss-icp (point-to-point, Geman-McClure kernel,
voxel-hash map) or small_gicp (VGICP over Gaussian voxels). Each returns the (4, 4) pose
of the source (the stored candidate) in the target's (the live query's) frame.
"""

import os

import numpy as np


def translation_search(source, target, guess, config):
    """Shift ``guess`` by the x-y grid step whose source cells best agree with the target's."""
    from kiss_icp.voxelization import voxel_down_sample
    c = config
    cell = c.translation_step_m
    # A dense boolean occupancy grid of the target: look-ups are plain indexing.
    lo = np.floor(target.min(0) / cell).astype(np.int64)
    target_idx = np.floor(target / cell).astype(np.int64) - lo
    dims = target_idx.max(0) + 1
    occupied = np.zeros(dims, dtype=bool)
    occupied[tuple(target_idx.T)] = True
    # Coarse source points, about one per two cells, keep the look-ups at ~1e5.
    source = voxel_down_sample(source, 2.0 * cell) @ guess[:3, :3].T + guess[:3, 3]
    steps = int(np.floor(c.translation_search_m / cell))
    offsets = np.arange(-steps, steps + 1)
    src_idx = np.floor(source / cell).astype(np.int64) - lo  # (n, 3)
    # Shifting by whole cells shifts the indices: (S, S, n) x and y indices.
    ix, iy, iz = np.broadcast_arrays(src_idx[None, None, :, 0] + offsets[:, None, None],
                                     src_idx[None, None, :, 1] + offsets[None, :, None],
                                     src_idx[None, None, :, 2])
    inside = ((ix >= 0) & (ix < dims[0]) & (iy >= 0) & (iy < dims[1])
              & (iz >= 0) & (iz < dims[2]))
    flat = np.ravel_multi_index((ix, iy, iz), dims, mode='clip')
    hits = occupied.ravel()[flat] & inside
    score = hits.sum(-1)
    bx, by = np.unravel_index(int(score.argmax()), score.shape)
    best = guess.copy()
    best[:2, 3] += cell * np.array([offsets[bx], offsets[by]], dtype=np.float64)
    return best


def kiss_icp_stages(registration, source, target, guess, config):
    """Run kiss-icp's point-to-point ICP per stage, coarse to fine."""
    from kiss_icp.mapping import VoxelHashMap
    from kiss_icp.voxelization import voxel_down_sample
    c = config
    pose = guess
    for voxel, max_corr, kernel in zip(c.stage_voxels_m, c.stage_max_correspondence_m,
                                       c.stage_kernels):
        voxel_map = VoxelHashMap(voxel, c.max_range_m * 2.0, 20)
        voxel_map.add_points(voxel_down_sample(target, 0.5 * voxel))
        moving = voxel_down_sample(source, 1.5 * voxel)
        pose = registration.align_points_to_map(moving, voxel_map, pose, max_corr, kernel)
    return pose


def small_gicp_stages(source, target, guess, config):
    """
    Run the stages with small_gicp's VGICP.

    The target's point covariances (10 neighbours) go into Gaussian voxels of each
    stage's size; the source's points are taken at 1.5 x the finest stage voxel.
    """
    import small_gicp
    c = config
    threads = c.max_threads or cores()
    target_cloud, _ = small_gicp.preprocess_points(
        target, downsampling_resolution=c.query_voxel_m, num_threads=threads)
    source_cloud, _ = small_gicp.preprocess_points(
        source, downsampling_resolution=1.5 * c.stage_voxels_m[-1], num_threads=threads)
    pose = guess
    for voxel in c.stage_voxels_m:
        voxel_map = small_gicp.GaussianVoxelMap(voxel)
        voxel_map.insert(target_cloud)
        pose = small_gicp.align(voxel_map, source_cloud, init_T_target_source=pose,
                                num_threads=threads,
                                max_iterations=c.gicp_max_iterations).T_target_source
    return pose


def cores() -> int:
    """Count the cores this process may run on."""
    return len(os.sched_getaffinity(0))
