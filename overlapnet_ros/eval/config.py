"""
The evaluation's settings: the protocol (EvaluationConfig) and its drift odometry.

The detector's own settings live in its DetectorConfig; config.yaml of a run holds both.
"""

from typing import Literal, Optional

from overlapnet_ros.core.images.ground_truth import GroundTruthConfig
from overlapnet_ros.core.mapping.pose_graph import PoseGraphConfig
from pydantic import BaseModel, ConfigDict, Field


class DriftConfig(BaseModel):
    """Odometry made from ground truth with injected random-walk drift (m, rad per metre)."""

    model_config = ConfigDict(extra='forbid')

    translation_per_m: float = Field(0.01, ge=0, description='sigma per axis per metre driven')
    rotation_rad_per_m: float = Field(1e-3, ge=0, description='yaw sigma per metre driven '
                                      '(roll and pitch: a tenth of it)')
    seed: int = Field(0, ge=0)


class EvaluationConfig(BaseModel):
    """Protocol settings; the detector's own settings live in its DetectorConfig."""

    model_config = ConfigDict(extra='forbid')

    exclude_recent: int = Field(100, ge=0, description='latest scans that are no candidates')
    query_stride: int = Field(10, ge=1, description='every k-th scan is a query (protocol: 1)')
    max_candidates: Optional[int] = Field(
        200, gt=0, description='thin each query database to at most this many candidates, '
        'evenly by scan index (None: all, the protocol)')
    loop_overlap: float = Field(0.3, ge=0, le=1, description='true loop: GT overlap above it')
    loop_radius_m: float = Field(
        20.0, gt=0, description='GT is computed for every candidate within this distance of '
        'the query; farther pairs count as non-loops unless some method ranks them')
    baselines: tuple[str, ...] = ('scan_context', 'm2dp', 'histogram')
    baseline_options: dict[str, dict] = Field(
        default_factory=dict, description='per baseline, its config fields, e.g. '
        '{m2dp: {max_points: 20000}}')
    compare: dict[str, str] = Field(
        default_factory=dict, description='other checkpoints scored in the same run, name -> '
        'path; their methods are reported as <method>@<name>')
    max_icp: int = Field(50, ge=0, description='true loops for the ICP seed comparison')
    odometry: Literal['internal', 'drift'] = Field(
        'internal', description="internal: the pipeline's KISS-ICP; drift: ground truth with "
        'injected drift (no odometry cost)')
    drift: DriftConfig = DriftConfig()
    ground_truth: GroundTruthConfig = GroundTruthConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()
    workers: int = Field(2, ge=1, description='processes for ground truth')
    progress: bool = True
