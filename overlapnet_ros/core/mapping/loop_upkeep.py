"""
How loops enter and leave the pose graph: one update for several, PCM, the residual test.

``LoopUpkeep`` is a part of ``PoseGraph`` (pose_graph.py), split off to keep one job per
module: it works on the graph's ``_loops`` (active loop factors by iSAM2 index), its PCM
vertices and its ``_update``, ``_innovation``, ``_reject`` and ``_failed``.
"""

import gtsam
from overlapnet_ros.core.mapping.guarded_isam import SolverError
from overlapnet_ros.core.mapping.outliers import Rejection, residual_chi2


class LoopUpkeep:
    """The loop-maintenance half of ``PoseGraph``; see the module docstring."""

    def _add_loops(self, loops) -> bool:
        """Add loop factors (Gaussian first) in one update; False if iSAM2 could not."""
        graph = gtsam.NonlinearFactorGraph()
        for loop in loops:
            graph.add(loop.gaussian())  # robust from the next update on (loop_factors.py)
        try:
            first = self._update(graph)
        except SolverError as error:
            for loop in loops:
                r = loop.record
                self._failed(f'the loop {r.t_query:.3f} s -> {r.t_match:.3f} s', error,
                             'left out')
                self._reject(Rejection(r, 'solver', float('nan')))
            return False
        for i, loop in enumerate(loops):
            self._loops[first + i] = loop
            self._to_robust.append(first + i)
        self.stats.loops_added += len(loops)
        return True

    def _consistent_set(self, loop):
        """PCM: add the loop as a vertex; the graph then holds the largest consistent set."""
        key = self._pcm.keys[-1] + 1 if len(self._pcm) else 0  # in order of arrival
        self._vertices[key] = loop
        self._pcm.add(key, loop.match, loop.query, loop.measured.matrix(), loop.cov,
                      self._nodes)
        for old in self._pcm.forget_oldest():  # in use: kept for good; else rejected for good
            self._vertices.pop(old)
        # By identity, in one pass each: a vertex is active while its factor is in _loops.
        index_of = {id(factor): i for i, factor in self._loops.items()}
        active = {key for key, v in self._vertices.items() if id(v) in index_of}
        clique = self._pcm.max_clique(keep=active)
        leave = [index_of[id(self._vertices[k])] for k in active - clique]
        if leave:
            try:
                self._update(remove=leave)
            except SolverError as error:
                self._failed('the consistency update', error, 'loops kept as they are')
                return
            for i in leave:
                self.stats.loops_added -= 1
                self._reject(Rejection(self._loops.pop(i).record, 'consistency', float('nan')))
        enter = [self._vertices[k] for k in sorted(clique - active)]
        for back in (v for v in enter if v is not loop):  # rejected before, now agreed on
            self.rejected = [r for r in self.rejected if r.record is not back.record]
            self.stats.loops_rejected -= 1
            self.stats.loops_readmitted += 1
        if loop not in enter:
            self._reject(Rejection(loop.record, 'consistency', float('nan')))
        self._add_loops(enter)

    def _is_active(self, loop) -> bool:
        return any(active is loop for active in self._loops.values())

    def _prune(self):
        """Remove the loop with the worst residual chi-square while it exceeds the threshold."""
        relinearised = False
        while self._loops:
            scores = {index: residual_chi2(self._innovation(loop)[2], loop.information)
                      for index, loop in self._loops.items()}
            worst = max(scores, key=scores.get)
            if scores[worst] <= self.chi2_threshold:
                return
            try:
                if not relinearised:
                    # One linear step from a drifted estimate is not the optimum: iterate
                    # once before taking a large residual as evidence against a loop.
                    self._update()
                    relinearised = True
                    continue
                relinearised = False
                self._update(remove=[worst])
            except SolverError as error:
                self._failed('the residual test', error, 'loops kept as they are')
                return
            self.stats.loops_added -= 1
            self._reject(Rejection(self._loops.pop(worst).record, 'residual', scores[worst]))
