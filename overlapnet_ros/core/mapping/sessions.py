"""
When an odometry message starts a new session: a chain with no trusted link to the last one.

A second drive replayed into a running pose graph, a restarted odometry (the detector after a
restart, a SLAM stack that was relaunched) or another odometry frame all publish poses that
have nothing to do with the previous message's. Their first node is tied to the graph's last
node by a weak link (``session_link_sigmas``) instead of an odometry factor, so that the new
session floats until a loop closure between the sessions places it in the map frame.

A break is one of: the message's frame id differs from the previous one's; no odometry for
``session_gap_s``; or a step no vehicle drives (``session_max_speed_mps``, e.g. a restarted
odometry at the identity, far from where the last one ended).
"""

from bisect import bisect_right

import numpy as np


def session_break(stamp: float, pose: np.ndarray, frame: str, last_stamp: float,
                  last_pose: np.ndarray, last_frame: str, config) -> str | None:
    """
    Return why the message at ``stamp`` starts a new session, or None if it continues one.

    pose, last_pose: (4, 4) odometry poses; frame, last_frame: their frame ids ('' is
    unknown and never differs); config: a PoseGraphConfig (session_gap_s,
    session_max_speed_mps; 0 disables a test).
    """
    if frame and last_frame and frame != last_frame:
        return f'odometry frame changed from {last_frame!r} to {frame!r}'
    dt = float(stamp) - float(last_stamp)
    if config.session_gap_s and dt > config.session_gap_s:
        return f'no odometry for {dt:.1f} s (session_gap_s {config.session_gap_s:g})'
    step = float(np.linalg.norm(pose[:3, 3] - last_pose[:3, 3]))
    if config.session_max_speed_mps and step > config.session_max_speed_mps * max(dt, 0.05):
        return (f'the odometry jumped {step:.1f} m in {dt:.2f} s (session_max_speed_mps '
                f'{config.session_max_speed_mps:g})')
    return None


class Sessions:
    """The first node of each session, the last frame id, and which sessions loops join."""

    def __init__(self):
        self.starts: list[int] = []
        self.frame = ''
        self.joined: set = set()  # (session, other session) pairs that active loops join

    def __len__(self) -> int:
        """Return the number of sessions."""
        return len(self.starts)

    def of(self, node: int) -> int:
        """Return the session (0, 1, ...) of a node index."""
        return bisect_right(self.starts, node) - 1

    def pair(self, match: int, query: int) -> tuple:
        """Return the sorted sessions of two nodes."""
        return tuple(sorted((self.of(match), self.of(query))))

    def gated(self, match: int, query: int) -> bool:
        """Whether odometry (or loops already in) relate the two nodes: the gate applies."""
        pair = self.pair(match, query)
        return pair[0] == pair[1] or pair in self.joined

    def rejoin(self, loops) -> tuple[int, bool]:
        """
        Recount from the active loop factors; return (loops between sessions, new join).

        new join: a pair of sessions is joined that was not before (it is to be settled).
        """
        ends = np.array([(f.match, f.query) for f in loops], dtype=np.int64).reshape(-1, 2)
        sessions = np.sort(np.searchsorted(self.starts, ends, side='right') - 1, axis=1)
        between = sessions[sessions[:, 0] != sessions[:, 1]]
        joined = set(map(tuple, between.tolist()))
        new = bool(joined - self.joined)
        self.joined = joined
        return len(between), new
