"""The settings of a loop verification (verification.py): stages, retry, acceptance test."""

from typing import Literal

from overlapnet_ros.core.geometry.covariance import Sigmas6
from pydantic import BaseModel, ConfigDict, Field, model_validator


class VerificationConfig(BaseModel):
    """ICP verification settings (metres, degrees)."""

    model_config = ConfigDict(extra='forbid')

    max_range_m: float = Field(100.0, gt=0, description='points farther are ignored')
    backend: Literal['kiss_icp', 'small_gicp'] = Field(
        'small_gicp', description='the registration of each stage: kiss_icp (point-to-point, '
        'Geman-McClure kernel, voxel-hash map) or small_gicp (VGICP: Gaussian voxels of each '
        "stage's size)")
    worker_process: bool = Field(
        False, description='run the ICP in a child process, off the GIL of intake and '
        'odometry (the node does by default)')
    process_niceness: int = Field(
        5, ge=0, le=19, description="added to the child process's niceness: on a busy "
        'machine the odometry and intake get the CPU first, the verification what is left')
    candidate_voxel_m: float = Field(
        0.75, gt=0, description='voxel of the stored candidate points (prepare_scan); up to '
        '1.5 x the finest stage voxel the result is that of the full scan')
    candidate_dtype: Literal['float16', 'float32'] = Field(
        'float16', description='coordinates of the stored candidate points (float16: 8 mm '
        'steps at 16-32 m, 3 cm at 64-100 m)')
    query_voxel_m: float = Field(
        0.25, gt=0, description='voxel of the live query scan, the map ICP aligns to and the '
        'reference of the fitness')
    translation_search_m: float = Field(
        10.0, ge=0, description='half-width of the x-y translation grid searched at the '
        'seeded yaw before ICP; 0 disables it')
    translation_step_m: float = Field(1.0, gt=0, description='grid step and occupancy cell')
    retry_yaw_offsets_deg: tuple[float, ...] = Field(
        (180.0, 90.0, -90.0), description='seeds of the retry: a yaw-seeded registration the '
        'test rejects is run again from the predicted yaw plus an offset; the correlation '
        'head confuses a street seen in reverse or across (validation drives: of 21 true '
        'pairs rejected from the predicted yaw, 6 pass from +180 and 6 more from +-90; none of '
        '407 false ones from any seed); () disables it')
    retry_registrations: int = Field(
        1, ge=0, description='how many of those offsets are registered, the best agreement '
        'of their translation search first, until one passes (each costs one registration; '
        'all of them: len(retry_yaw_offsets_deg)); 0 disables the retry')
    stage_voxels_m: tuple[float, ...] = Field(
        (1.0, 0.5), description='kiss-icp map voxel per stage, coarse to fine')
    stage_max_correspondence_m: tuple[float, ...] = Field((3.0, 1.0))
    stage_kernels: tuple[float, ...] = Field(
        (1.0, 0.3), description="Geman-McClure scale per stage (kiss-icp's 'kernel'; the "
        'last one also weighs the eq. 13 covariance)')
    max_iterations: int = Field(100, gt=0, description='per stage (kiss_icp)')
    gicp_max_iterations: int = Field(
        30, gt=0, description='per stage (small_gicp; it converges in 5-15 on true loops, '
        'the cap bounds the time spent on a false candidate)')
    convergence_criterion: float = Field(1e-4, gt=0)
    max_threads: int = Field(0, ge=0, description='threads of the registration; 0: all cores')
    inlier_distance_m: float = Field(0.5, gt=0, description='a query point within it is an inlier')
    min_fitness: float = Field(0.5, ge=0, le=1, description='accept: inlier fraction at least')
    max_rmse_m: float = Field(0.25, gt=0, description='accept: inlier RMSE at most')
    min_sigmas: Sigmas6 = Field(
        (0.05, 0.05, 0.05, 0.005, 0.005, 0.005),
        description='floor added to the eq. 13 covariance, x y z roll pitch yaw (m, rad): '
        'residual-based covariances ignore discretisation and scene change')

    @model_validator(mode='after')
    def _stages_agree(self):
        n = len(self.stage_voxels_m)
        if n == 0 or len(self.stage_max_correspondence_m) != n or len(self.stage_kernels) != n:
            raise ValueError('stage_voxels_m, stage_max_correspondence_m and stage_kernels '
                             'need the same non-zero length')
        if min(self.stage_voxels_m + self.stage_max_correspondence_m + self.stage_kernels) <= 0:
            raise ValueError('stage values must be positive')
        return self
