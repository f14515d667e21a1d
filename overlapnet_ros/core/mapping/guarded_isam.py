"""
iSAM2 that survives an update it cannot solve: the graph goes back to its last good state.

GTSAM throws from ``ISAM2.update`` (e.g. "Indeterminate linear system") after it has taken
in the new factors and values, and the failing factor then poisons every later update. This
wrapper keeps its own copy of the factors in the graph; after a failed update it rebuilds
iSAM2 from that copy, at the last linearisation point of the old variables, and raises
SolverError. Factor indices are its own and stay valid across a rebuild. The rebuilt graph
was solved before, so its batch solve is not expected to fail; if it does, GTSAM's
RuntimeError goes up as it is.
"""

import gtsam
import numpy as np


class SolverError(RuntimeError):
    """An iSAM2 update could not be solved; the graph and estimate are as before it."""


def isam2_params(rotation_rad: float, translation_m: float) -> gtsam.ISAM2Params:
    """
    iSAM2 settings: relinearise a Pose3 whose update exceeds either threshold.

    The thresholds apply per tangent component, GTSAM order (rotation, translation); the
    map's key is the variables' symbol character, none for plain integer keys. Every update
    checks (``relinearizeSkip`` 1): a loop's swap to its robust factor relies on it.
    """
    thresholds = gtsam.ISAM2ThresholdMap()
    thresholds.insert(('\0', np.array([rotation_rad] * 3 + [translation_m] * 3)))
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(thresholds)
    params.relinearizeSkip = 1
    return params


class GuardedISAM2:
    """``gtsam.ISAM2`` with stable factor indices and a rebuild after a failed update."""

    def __init__(self, params: gtsam.ISAM2Params):
        self._params = params
        self._isam = gtsam.ISAM2(params)
        self._factors: list = []  # by our index; None once removed
        self._inner: dict[int, int] = {}  # our index -> iSAM2's
        self.rebuilds = 0

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               remove=()) -> list[int]:
        """
        Add factors and values, remove factors (our indices); return the new factors' indices.

        Raises SolverError, with the graph as before the call, when iSAM2 fails.
        """
        try:
            result = self._isam.update(graph, values, [self._inner[i] for i in remove])
        except RuntimeError as error:
            self._rebuild(values)
            # GTSAM's first paragraph says what failed; the rest is general advice.
            raise SolverError(' '.join(str(error).strip().split('\n\n')[0].split())) from None
        for index in remove:
            self._factors[index] = None
            del self._inner[index]
        new = []
        for i, inner in zip(range(graph.size()), result.getNewFactorsIndices()):
            new.append(len(self._factors))
            self._inner[new[-1]] = inner
            self._factors.append(graph.at(i))
        return new

    def _rebuild(self, failed_values: gtsam.Values):
        """Rebuild iSAM2 from the kept factors, without the values of the failed update."""
        point = gtsam.Values(self._isam.getLinearizationPoint())
        for key in failed_values.keys():
            if point.exists(key):
                point.erase(key)
        graph = gtsam.NonlinearFactorGraph()
        for index, factor in enumerate(self._factors):
            if factor is not None:
                self._inner[index] = graph.size()
                graph.add(factor)
        self._isam = gtsam.ISAM2(self._params)
        self._isam.update(graph, point)
        self.rebuilds += 1

    def factors(self) -> list:
        """Return the factors in the graph now, in the order they came."""
        return [factor for factor in self._factors if factor is not None]

    def estimate(self) -> gtsam.Values:
        """Return the current estimate of all variables."""
        return self._isam.calculateEstimate()

    def estimate_pose3(self, key: int) -> gtsam.Pose3:
        """Return the current estimate of one Pose3 variable."""
        return self._isam.calculateEstimatePose3(key)

    def marginal_covariance(self, key: int):
        """Return the (6, 6) marginal covariance of one variable, GTSAM tangent order."""
        return self._isam.marginalCovariance(key)
