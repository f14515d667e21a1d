"""
The ``detector`` node's ROS parameters: its own settings and those of DetectorConfig.

``NodeConfig`` holds what only the node has (topics, frames, QoS, the intake queue);
``PARAMETERS`` declares it beside the core's ``DetectorConfig``, whose sections keep their
dotted names except for the short aliases of the selector settings users set most.
``config/detector.yaml`` lists every one with its default.
"""

from typing import Literal

from overlapnet_ros.core.detection.detector import DetectorConfig
from overlapnet_ros.ros.parameters import ParameterSchema
from pydantic import BaseModel, ConfigDict, Field

# Short ROS names for the DetectorConfig fields users set most; the rest keep dotted paths.
ALIASES = {'odometry_source': 'odometry.source', 'exclude_recent': 'selector.exclude_recent',
           'gate_probability': 'selector.gate_probability',
           'place_radius_m': 'selector.place_radius_m', 'top_k': 'selector.top_k',
           'mode': 'selector.mode', 'min_overlap': 'selector.min_overlap',
           'gate': 'selector.gate', 'max_candidates': 'selector.max_candidates',
           'descriptor_top_k': 'selector.descriptor_top_k',
           'descriptor_weight': 'selector.descriptor_weight'}
NOT_PARAMETERS = ('keep_scores',)  # evaluation only
# Where the node's default differs from the core's: intake and search call torch from two
# threads at once, and a shared multi-thread pool then stalls (measured on 2 busy cores:
# leg p50 9 ms with 1 thread, 590 ms with 2).
# KISS-ICP holds the GIL while it registers: the node runs the odometry and the loop
# verification in child processes.
NODE_DEFAULTS = {'threads': 1, 'odometry.internal.worker_process': True,
                 'verification.worker_process': True}
DESCRIPTIONS = {
    'weights': "OverlapNet checkpoint; '': the shipped overlapnet_ros/models/default.pt",
    'device': 'cpu | cuda: where the leg and the heads run',
    'threads': 'torch threads per call; 1: intake and search run side by side on their own '
               "threads; 0: torch's default (all cores)",
    'persistence_dir': 'folder of atomic checkpoints (cache + stored scans): resumed from at '
                       "start, written periodically and at shutdown; '': no persistence",
    'checkpoint_every_scans': 'with persistence_dir: checkpoint after this many searched '
                              'scans; 0: only at shutdown',
    'checkpoint_every_s': 'with persistence_dir: checkpoint after this many seconds with new '
                          'scans; 0: never by time',
    'selector.mode': "best_overlap | cov_nearest_of_top_k (the paper's CovNearestOfTop10)",
    'selector.top_k': 'predicted overlaps kept before the ranking',
    'selector.max_candidates': 'at most this many gated candidates per query, nearest first '
                               '(other sessions: the descriptor shortlist); 0: all',
    'odometry.internal.voxel_size_m': 'KISS-ICP map voxel; 0: max_range_m / 100',
    'cache.max_entries': 'bound on cached scans; 0: unbounded',
    'cache.max_bytes': 'bound on the bytes of the cached scans, embeddings and stored clouds '
                       '(drop_oldest / refuse past it); 0: unbounded',
    'cache.when_full': 'drop_oldest | refuse: what a full cache does with a new scan',
    'odometry.internal.deskew': "KISS-ICP deskewing with the cloud's per-point time field "
                                '(t, time, timestamp or time_offset)',
    'odometry.internal.max_points_per_voxel': 'KISS-ICP max_points_per_voxel',
    'odometry.internal.max_iterations': 'KISS-ICP ICP iterations per scan',
    'odometry.internal.convergence_criterion': 'KISS-ICP convergence criterion',
    'odometry.internal.initial_threshold_m': 'KISS-ICP adaptive threshold at start',
    'odometry.internal.min_motion_m': 'KISS-ICP minimum motion to adapt the threshold',
    'verification.stage_max_correspondence_m': 'ICP max correspondence distance per stage',
    'verification.convergence_criterion': 'ICP convergence criterion per stage'}


class NodeConfig(BaseModel):
    """Topics, frames, QoS and the intake queue; the pipeline's settings are DetectorConfig."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    cloud_topic: str = Field('/points', min_length=1, description='sensor_msgs/PointCloud2 in')
    cloud_reliability: Literal['best_effort', 'reliable'] = Field(
        'best_effort', description='best_effort: sensor-data QoS; reliable: no loss from a '
        'RELIABLE publisher such as a bag replay')
    odometry_topic: str = Field('/odometry', min_length=1, description='nav_msgs/Odometry in '
                                '(odometry_source: topic)')
    odometry_out_topic: str = Field('/overlapnet/odometry', min_length=1,
                                    description='nav_msgs/Odometry out (odometry_source: '
                                    'internal), pose covariance included')
    loop_topic: str = Field('/loop_closures', min_length=1,
                            description='std_msgs/Float64MultiArray 48-value loop records')
    markers_topic: str = Field('/loop_closures/markers', min_length=1,
                               description='visualization_msgs/MarkerArray, one line per loop')
    lio_sam_topic: str = Field('', description='[t_query, t_match] Float64MultiArray for '
                               "LIO-SAM, e.g. lio_loop/loop_closure_detection; '': off")
    frame_id: str = Field('odom', min_length=1, description='odometry frame of the markers '
                          "and of the odometry out (topic source: the input's frame)")
    cloud_depth: int = Field(20, ge=1, description='history of the cloud subscription: '
                             'clouds DDS holds while the intake is busy (2 s at 10 Hz)')
    queue_size: int = Field(5, ge=1, description='tracked scans waiting for the search (a '
                            'full queue drops one, counted: the search sheds load)')
    odometry_queue_size: int = Field(
        100, ge=1, description='embedded scans waiting for the odometry, which takes every '
        'scan in order (10 s at 10 Hz; past it a scan is dropped and counted)')
    search_yield_backlog: int = Field(
        30, ge=0, description='when this many scans wait for the odometry, the search tries '
        'only the loop it follows (one head, the finest ICP stage: scans_follow_only) and '
        'skips the full search; a scan with none is not searched (scans_dropped_load, '
        'scans_yielded_to_odometry): under overload the odometry gets the CPU, and never a '
        'gap; 0: never')
    drop_policy: Literal['drop_oldest', 'drop_newest'] = Field(
        'drop_oldest', description='which scan a full queue drops (counted)')
    odometry_wait_s: float = Field(0.5, ge=0, description='topic source: how long a scan '
                                   'waits for odometry at its stamp before it is tracked')
    label_encoding: Literal['semantic_kitti', 'class'] = Field(
        'semantic_kitti', description="a model with semantics: the clouds' uint32 label "
        'field holds SemanticKITTI ids (lower 16 bits), or class indices 0-19')
    min_points: int = Field(100, ge=1, description='clouds with fewer points are skipped')
    max_points: int = Field(2_000_000, ge=1, description='clouds claiming more points '
                            '(width x height) are skipped before decoding')
    diagnostics_period_s: float = Field(1.0, gt=0, description='seconds between diagnostics')


PARAMETERS = ParameterSchema((NodeConfig, DetectorConfig), aliases=ALIASES,
                             defaults=NODE_DEFAULTS, descriptions=DESCRIPTIONS,
                             exclude=NOT_PARAMETERS)
