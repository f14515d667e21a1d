"""
Loop tracking: follow a revisit from one scan to the next with the odometry.

A revisit lasts many scans, and once one of them has closed a loop the odometry carries that
constraint along. Query i' accepted at pose ``T`` in its match m''s frame puts the odometry
frame's correction at ``C = P_m' T P_i'^-1`` (P: odometry poses of this session), so a later
query i is expected at ``W = C P_i``, near the cached keyframe j closest to that position,
at ``P_j^-1 W`` in j's frame. The detector then runs the heads on (i, j) alone and, when
their overlap passes ``min_overlap``, the finest registration stage from that guess with
the verification's usual test (``Verifier.verify(refine=True)``): no gate, descriptor
shortlist, heads over every candidate, translation search or coarse stage. A scan whose
followed candidate fails gets the full search, and tracking stops until the next loop.

Odometry drift over ``max_gap_scans`` (a few metres of driving) is centimetres, inside the
finest stage's basin; a place the old drive did not pass (``max_offset_m`` from every
keyframe) is left to the full search. A loop into an earlier session (a persisted cache,
``persistence_dir``) is followed the same way: ``C`` then maps this session's odometry
frame into that session's, and the keyframe is one of that session's.
"""

from dataclasses import dataclass

import numpy as np
from overlapnet_ros.core.geometry import lie
from pydantic import BaseModel, ConfigDict, Field


class LoopTrackingConfig(BaseModel):
    """When a verified loop is followed to the next scans."""

    model_config = ConfigDict(extra='forbid')

    enabled: bool = Field(True, description='follow the last verified loop with the odometry '
                          '(False: every scan gets the full search, as in the paper)')
    max_gap_scans: int = Field(
        30, ge=1, description='follow a loop at most this many scans after the query that '
        'closed it (3 s at 10 Hz; searches shed for load count too)')
    max_offset_m: float = Field(
        5.0, gt=0, description='the nearest keyframe to the predicted position must be this '
        'close (m), else the full search runs')


@dataclass
class FollowedCandidate:
    """The keyframe a followed loop predicts: its cache row and the query-in-it guess."""

    row: int
    scan_index: int
    stamp: float
    guess: np.ndarray  # (4, 4) the query in the candidate's frame
    offset_m: float    # distance of the predicted position to the keyframe


class LoopTracker:
    """The last verified loop of a session, as an odometry-frame correction."""

    def __init__(self, config: LoopTrackingConfig | None = None):
        self.config = config or LoopTrackingConfig()
        self._last = None  # (query scan index, its session, the match's, (4, 4) correction C)

    def accept(self, query_index: int, query_pose, match_pose, loop_pose, session: int,
               match_session: int | None = None):
        """
        Remember a verified loop: query pose P_i', match pose P_m' (odometry poses).

        loop_pose: (4, 4) the query in the match's frame (``Verification.pose``); session:
        the query's; match_session: the match's (None: the same), whose odometry frame
        ``match_pose`` is in. A loop without both odometry poses is not followed.
        """
        if not self.config.enabled or query_pose is None or match_pose is None:
            self.forget()
            return
        correction = np.asarray(match_pose) @ np.asarray(loop_pose) @ lie.inverse(query_pose)
        self._last = (int(query_index), int(session),
                      int(session if match_session is None else match_session), correction)

    def forget(self):
        """
        Stop following (the followed candidate failed); an odometry reset needs none.

        A reset starts a new cache session (``LoopDetector.track``), which ``predict``
        already refuses, even when the search skipped the scan that reset.
        """
        self._last = None

    def predict(self, cache, query_index: int, query_pose, exclude_recent: int
                ) -> FollowedCandidate | None:
        """
        Return the keyframe the last loop predicts for this query, or None.

        cache: the FeatureCache (read under the detector's lock); query_pose: (4, 4)
        odometry pose of the query. Candidates are rows of the last match's session more
        than ``exclude_recent`` scans before the query, as for the full search.
        """
        if self._last is None or query_pose is None:
            return None
        last_index, session, match_session, correction = self._last
        if session != cache.session or query_index - last_index > self.config.max_gap_scans:
            return None  # an odometry reset since (a new session), or too long ago
        rows = np.flatnonzero((query_index - cache.scan_indices > exclude_recent)
                              & (cache.sessions == match_session))
        if not len(rows):
            return None
        poses = cache.poses[rows]
        expected = correction @ np.asarray(query_pose)
        offsets = np.linalg.norm(poses[:, :3, 3] - expected[:3, 3], axis=1)
        best = int(np.argmin(np.where(np.isfinite(offsets), offsets, np.inf)))
        if not offsets[best] <= self.config.max_offset_m:
            return None
        row = int(rows[best])
        return FollowedCandidate(row, int(cache.scan_indices[row]), float(cache.stamps[row]),
                                 lie.inverse(poses[best]) @ expected, float(offsets[best]))
