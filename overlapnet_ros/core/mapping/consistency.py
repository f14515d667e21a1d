"""
Pairwise consistency maximisation (PCM, Mangelson et al., ICRA 2018) over the loops.

Two loops a (match m_a -> query q_a, measured Z_a) and b are consistent when the cycle they
close with the odometry, ``E = Z_a^-1 O(m_a -> m_b) Z_b O(q_b -> q_a)``, is the identity
within its covariance: both loop noises plus the two odometry-chain covariances, each
moved to the cycle's end by the adjoint of what follows it (right perturbations, GTSAM
tangent order). The loops kept are the largest set of mutually consistent ones, a maximum
clique of the consistency graph, found with a greedy heuristic. Per-loop chi-square tests
cannot see a group of wrong loops that agree with each other; the clique can, once the true
loops outnumber them.

The graph holds at most ``window`` vertices: the oldest leave it (``forget_oldest``), and
the caller keeps those in use for good. So a new loop costs O(window), not O(loops so far):
a looped soak closed 5,000 loops in 30 min, and every test against all of them grew the
pose graph's update past 300 ms.
"""

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.gtsam_tangent import adjoint

# How many of the best-connected loops seed the greedy clique search.
SEEDS = 8


def _log_tangent(pose: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (..., 6) logarithm in GTSAM tangent order (rotation first)."""
    twist = lie.log(pose)
    return np.concatenate([twist[..., 3:], twist[..., :3]], axis=-1)


class PairwiseConsistency:
    """The loops seen so far (vertices) and which pairs of them agree (edges)."""

    def __init__(self, threshold: float, window: int = 0):
        self.threshold = threshold  # chi-square (6 dof) of a consistent cycle
        self.window = window  # most vertices held; 0: no bound
        self.keys: list = []  # the caller's key per vertex
        self._match = np.zeros(0, int)
        self._query = np.zeros(0, int)
        self._measured = np.zeros((0, 4, 4))
        self._cov = np.zeros((0, 6, 6))  # tangent covariance of each measured pose
        self._edges = np.zeros((0, 0), bool)

    def __len__(self) -> int:
        """Return the number of vertices."""
        return len(self.keys)

    def add(self, key, match: int, query: int, measured: np.ndarray, cov: np.ndarray,
            nodes) -> int:
        """
        Add a loop; returns how many loops it agrees with.

        nodes: the pose graph's OdometryNodes (odometry poses and chain covariances).
        """
        agree = self._consistent(match, query, measured, cov, nodes)
        n = len(self.keys)
        edges = np.zeros((n + 1, n + 1), bool)
        edges[:n, :n], edges[n, :n], edges[:n, n] = self._edges, agree, agree
        self._edges = edges
        self.keys.append(key)
        self._match = np.append(self._match, match)
        self._query = np.append(self._query, query)
        self._measured = np.concatenate([self._measured, measured[None]])
        self._cov = np.concatenate([self._cov, cov[None]])
        return int(agree.sum())

    def forget_oldest(self) -> list:
        """Drop the oldest vertices beyond the window; return their keys."""
        excess = len(self.keys) - self.window if self.window else 0
        if excess <= 0:
            return []
        gone, self.keys = self.keys[:excess], self.keys[excess:]
        self._match, self._query = self._match[excess:], self._query[excess:]
        self._measured, self._cov = self._measured[excess:], self._cov[excess:]
        self._edges = self._edges[excess:, excess:]
        return gone

    def max_clique(self, keep=()) -> set:
        """
        Keys of a largest set of mutually consistent loops.

        keep: keys of a clique in use; it is extended and kept unless a strictly larger
        clique is found, so that equal alternatives do not make the graph flip.
        """
        if not self.keys:
            return set()
        index = {key: i for i, key in enumerate(self.keys)}
        kept = [index[k] for k in keep if k in index]
        edges = self._edges
        degree = edges.sum(1)
        best = self._grow(edges, kept)
        covered = set()  # members of cliques grown from a seed: growing from them repeats
        for seed in np.argsort(-degree, kind='stable')[:SEEDS]:
            if degree[seed] + 1 <= len(best):
                break
            if seed in covered:
                continue
            clique = self._grow(edges, [int(seed)])
            covered.update(clique)
            if len(clique) > len(best):
                best = clique
        return {self.keys[i] for i in best}

    @staticmethod
    def _grow(edges: np.ndarray, clique: list) -> list:
        """
        Extend a clique greedily by the candidate with the most candidate neighbours.

        The ranking is recomputed only when a taken vertex rules out other candidates, so
        a set that agrees with itself (true loops, the usual case) costs O(n) per vertex.
        """
        candidates = np.ones(len(edges), bool)
        for v in clique:
            candidates &= edges[v]
        clique = list(clique)
        while candidates.any():
            pool = np.flatnonzero(candidates)
            inner = edges[np.ix_(pool, pool)].sum(1)
            for v in pool[np.argsort(-inner, kind='stable')]:
                if not candidates[v]:
                    continue
                left = int(candidates.sum())
                clique.append(int(v))
                candidates &= edges[v]
                if candidates.sum() < left - 1:  # others ruled out: rank the rest again
                    break
        return clique

    def _consistent(self, match, query, measured, cov, nodes) -> np.ndarray:
        """(n,) whether the new loop closes a consistent cycle with each vertex."""
        if not len(self.keys):
            return np.zeros(0, bool)
        odom = nodes.poses
        z_a, z_b = self._measured, measured
        o_m = lie.inverse(odom[self._match]) @ odom[match]  # O(m_a -> m_b)
        o_q = lie.inverse(odom[query]) @ odom[self._query]  # O(q_b -> q_a)
        n = len(self._match)
        cov_m = nodes.chain_covariances(self._match, np.full(n, match))
        cov_q = nodes.chain_covariances(np.full(n, query), self._query)
        # E = X1 X2 X3 X4 with X1 = Z_a^-1, X2 = O(m_a -> m_b), X3 = Z_b, X4 = O(q_b -> q_a)
        after3 = z_b @ o_q
        after2 = o_m @ after3
        cycle = lie.inverse(z_a) @ after2
        cov_x1 = lie.transport(self._cov, adjoint(z_a))  # the inverse of Z_a, body frame
        total = (lie.transport(cov_x1, adjoint(lie.inverse(after2)))
                 + lie.transport(cov_m, adjoint(lie.inverse(after3)))
                 + lie.transport(cov, adjoint(lie.inverse(o_q)))
                 + cov_q)
        error = _log_tangent(cycle)
        chi2 = np.einsum('ni,ni->n', error, np.linalg.solve(total, error[..., None])[..., 0])
        return chi2 <= self.threshold
