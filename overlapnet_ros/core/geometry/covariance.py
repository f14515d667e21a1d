"""
Pose covariances: from ICP correspondences, along a chain, and the Mahalanobis distance.

Paper eq. 13 (from correspondences), eq. 14-15 (propagation), eq. 16 (distance in se(3)).

Eq. 13, point-to-point: for correspondences (p_i in the moving scan, q_i in the fixed one)
at the final pose T = (R, t), residuals ``r_i = R p_i + t - q_i`` (3 values each) and robust
weights w_i, ``Sigma = (1/K) * E / (N - M) * (J^T W J)^-1`` with ``E = sum w_i |r_i|^2``,
N = 3 x correspondences scalar residuals, M = 6 and K Huber's correction factor
``1 + (M / N) var(psi') / mean(psi')^2`` (Huber 1981, sec. 7.6); K - 1 is ~1e-3 for
thousands of correspondences, so it hardly matters. The Jacobian is taken for the ROS
perturbation (lie.py): ``dr_i / d(dt, dphi) = [I, -[R p_i]x]``; ``covariance_ros`` returns
the result in that frame, x, y, z, roll, pitch, yaw.

Chain (eq. 15, generalised): with the increment ``U_k = T_(k-1)^-1 T_k`` uncertain in its
body frame (``C_k``), its world-frame contribution is ``G_k = Ad(T_k) C_k Ad(T_k)^T`` and
``P_i = sum_(k <= i) G_k`` is the (left) covariance of T_i. The relative pose ``T_j^-1 T_i``
then has the body-frame covariance ``Ad(T_i^-1) (P_i - P_j) Ad(T_i^-1)^T``, exactly the
first-order chain composition ``Sigma <- Ad(U^-1) Sigma Ad(U^-1)^T + C`` from j to i, for
all j at once. P_i - P_j is a sum of PSD terms, so it stays PSD up to rounding.
"""

from functools import lru_cache

import numpy as np
from overlapnet_ros.core.geometry import lie

M_DOF = 6
# Six standard deviations in ROS order x, y, z (m), roll, pitch, yaw (rad).
Sigmas6 = tuple[float, float, float, float, float, float]


def geman_mcclure(residual_sq: np.ndarray, kernel: float):
    """
    KISS-ICP's robust kernel on squared residuals r^2 (m^2), scale ``kernel``.

    Returns the IRLS weights ``w = k^2 / (k + r^2)^2`` and psi'(r) for psi(r) = w(r) r,
    ``k^2 (k - 3 r^2) / (k + r^2)^3``, both (n,).
    """
    denom = kernel + residual_sq
    return kernel ** 2 / denom ** 2, kernel ** 2 * (kernel - 3.0 * residual_sq) / denom ** 3


def huber_correction(dpsi: np.ndarray, n_scalar: int) -> float:
    """Huber's correction factor K = 1 + (M / N) var(psi') / mean(psi')^2 (1 if undefined)."""
    dpsi = np.asarray(dpsi, dtype=np.float64)
    mean = float(dpsi.mean()) if dpsi.size else 0.0
    if mean <= 0:
        return 1.0
    return 1.0 + M_DOF / n_scalar * float(dpsi.var()) / mean ** 2


def covariance_ros(source_world: np.ndarray, target: np.ndarray, pose: np.ndarray,
                   kernel: float | None = None) -> np.ndarray:
    """
    Eq. 13 covariance of an ICP pose from its final correspondences.

    source_world: (n, 3) moving points already transformed by ``pose`` (R p + t); target:
    (n, 3) their fixed correspondences; pose: (4, 4) the estimate; kernel: Geman-McClure
    scale (m^2, as KISS-ICP's) or None for least squares. Returns (6, 6) ROS-order
    covariance (m^2, rad^2) of the pose in its parent (fixed) frame. Raises ValueError with
    fewer than 3 correspondences.
    """
    source_world = np.asarray(source_world, dtype=np.float64)
    n = len(source_world)
    if n < 3:
        raise ValueError(f'need at least 3 correspondences for a covariance, got {n}')
    residual = source_world - target
    residual_sq = (residual ** 2).sum(1)
    if kernel is None:
        w = dpsi = np.ones(n)
    else:
        w, dpsi = geman_mcclure(residual_sq, kernel)
    # The rotation acts about the pose's position: the lever arm is R p = (R p + t) - t.
    lever = source_world - pose[:3, 3]
    wl = w[:, None] * lever
    info = np.zeros((6, 6))
    info[:3, :3] = w.sum() * np.eye(3)
    # J_i = [I, -[l_i]x]: the cross blocks are sums of -w [l]x, the rotation block of
    # w [l]x^T [l]x = w (|l|^2 I - l l^T).
    info[:3, 3:] = -lie.hat(wl.sum(0))
    info[3:, :3] = info[:3, 3:].T
    info[3:, 3:] = (wl * lever).sum() * np.eye(3) - wl.T @ lever
    n_scalar = 3 * n
    energy = float((w * residual_sq).sum())
    k = huber_correction(dpsi, n_scalar)
    cov = energy / (n_scalar - M_DOF) / k * np.linalg.pinv(info, hermitian=True)
    return 0.5 * (cov + cov.T)


def floor_covariance(cov: np.ndarray, min_sigmas) -> np.ndarray:
    """Add a diagonal floor: (..., 6, 6) cov + diag(min_sigmas^2) (ROS or tangent order)."""
    return np.asarray(cov) + np.diag(np.asarray(min_sigmas, dtype=np.float64) ** 2)


def chain_increment(cum_world_prev: np.ndarray, pose: np.ndarray,
                    increment_cov_body: np.ndarray) -> np.ndarray:
    """
    Cumulative world covariance after one more increment (eq. 15 in the world frame).

    cum_world_prev: (6, 6) P_(i-1); pose: (4, 4) T_i; increment_cov_body: (6, 6) C_i of
    ``T_(i-1)^-1 T_i`` in frame i. Returns P_i = P_(i-1) + Ad(T_i) C_i Ad(T_i)^T.
    """
    return cum_world_prev + lie.body_to_world(increment_cov_body, pose)


def relative_covariance(query_pose: np.ndarray, query_cum: np.ndarray,
                        cums: np.ndarray) -> np.ndarray:
    """
    Body-frame covariance of ``T_j^-1 T_query`` for K earlier poses, along the chain.

    query_pose (4, 4), query_cum (6, 6): the query's pose and cumulative world covariance;
    cums (K, 6, 6): cumulative world covariances of the earlier scans j (their poses are not
    needed: the chain from j to the query is summarised by P_query - P_j). Returns (K, 6, 6)
    in the query's frame, (rho, phi) order, symmetrised.
    """
    diff = np.asarray(query_cum)[None] - np.asarray(cums)
    diff = 0.5 * (diff + np.swapaxes(diff, -1, -2))
    return lie.transport(diff, lie.adjoint(lie.inverse(query_pose))[None])


def mahalanobis(xi: np.ndarray, cov: np.ndarray, min_variance: float = 1e-12) -> np.ndarray:
    """
    Mahalanobis distances sqrt(xi^T cov^-1 xi) of (K, D) vectors under (K, D, D) covariances.

    Eigenvalues are floored at ``min_variance`` so a rank-deficient or slightly indefinite
    covariance (rounding in P_i - P_j) gives a finite, large distance instead of NaN.
    """
    xi = np.asarray(xi, dtype=np.float64)
    vals, vecs = np.linalg.eigh(np.asarray(cov, dtype=np.float64))
    vals = np.maximum(vals, min_variance)
    proj = (np.swapaxes(vecs, -1, -2) @ xi[..., None])[..., 0]
    return np.sqrt((proj ** 2 / vals).sum(-1))


@lru_cache(maxsize=64)
def chi_square_radius(probability: float, dof: int) -> float:
    """
    Mahalanobis radius that holds ``probability`` of a ``dof``-dimensional Gaussian.

    sqrt of the chi-square quantile: a calibrated covariance puts a true match within it with
    that probability (0.997: 3.73 for 3 dof, 4.45 for 6; 3 holds only 0.971 and 0.826).
    """
    from scipy.stats import chi2
    if not 0.0 < probability < 1.0:
        raise ValueError(f'probability must be in (0, 1), got {probability}')
    return float(np.sqrt(chi2.ppf(probability, dof)))


def mahalanobis_to_ball(xi: np.ndarray, cov: np.ndarray, radius: float,
                        min_variance: float = 1e-12, iterations: int = 100,
                        cutoff: float = np.inf) -> np.ndarray:
    """
    Mahalanobis distances of (K, D) vectors to the ball {(y, 0): |y| <= radius}.

    The first three entries of xi are a position (m), the rest (rotation, D = 6) must be zero
    in the set: the distance from the estimate to the nearest pure offset of at most
    ``radius`` metres, min over y of the Mahalanobis norm of ``xi - (y, 0)`` under (K, D, D)
    ``cov``. It is at most the distance at the true offset, so when the true offset is within
    the radius the test ``distance <= chi_square_radius(p, D)`` passes with probability >= p.
    radius 0 is ``mahalanobis``. The rotation part is conditioned out exactly (Schur
    complement); the ball constraint is a trust-region problem solved by bisection on its
    multiplier (log scale). Returns (K,).

    cutoff: rows (of a 2-D ``xi``) whose distance is provably above it are not solved and
    get inf: those with ``(|x_a| - radius) / sqrt(trace(cov_aa) + min_variance) > cutoff``,
    a lower bound (the position part alone, under its marginal covariance, whose largest
    variance is at most its trace). A gate then solves only the rows it may keep.
    """
    xi = np.asarray(xi, dtype=np.float64)
    cov = np.broadcast_to(np.asarray(cov, dtype=np.float64), xi.shape + xi.shape[-1:])
    if np.isfinite(cutoff) and xi.ndim == 2:
        offset = np.sqrt(np.einsum('ki,ki->k', xi[:, :3], xi[:, :3]))
        spread = np.einsum('kii->k', cov[:, :3, :3]) + min_variance
        near = np.maximum(offset - radius, 0.0) <= cutoff * np.sqrt(spread)
        out = np.full(len(xi), np.inf)
        out[near] = mahalanobis_to_ball(xi[near], cov[near], radius, min_variance, iterations)
        return out
    if radius <= 0 or not len(xi):
        return mahalanobis(xi, cov, min_variance)
    vals, vecs = np.linalg.eigh(cov)
    precision = (vecs / np.maximum(vals, min_variance)[..., None, :]) @ np.swapaxes(vecs, -1, -2)
    # With P = cov^-1, the quadratic in the offset y has Hessian P_aa and centre
    # c = x_a + P_aa^-1 P_ab x_b; what y cannot explain is x_b's conditional part.
    p_aa, p_ab = precision[..., :3, :3], precision[..., :3, 3:]
    centre = xi[..., :3] + np.linalg.solve(p_aa, (p_ab @ xi[..., 3:, None]))[..., 0]
    rest = (np.einsum('...i,...ij,...j->...', xi, precision, xi)
            - np.einsum('...i,...ij,...j->...', centre, p_aa, centre))
    # min over |y| <= r of (c - y)^T A (c - y), A = P_aa = V diag(1/s) V^T:
    # y_k = c_k / (1 + mu s_k) in the eigenbasis, mu >= 0 such that |y| = r.
    inv_s, basis = np.linalg.eigh(p_aa)
    s = 1.0 / np.maximum(inv_s, 1.0 / np.finfo(np.float64).max)
    c = (np.swapaxes(basis, -1, -2) @ centre[..., None])[..., 0]
    norm = np.linalg.norm(c, axis=-1)
    outside = norm > radius
    excess = np.where(outside, norm / radius - 1.0, 0.0)
    lo = np.log(np.maximum(excess / s.max(-1), 1e-300))
    hi = np.log(np.maximum(excess / s.min(-1), 1e-300))
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        y_sq = ((c / (1.0 + np.exp(mid)[..., None] * s)) ** 2).sum(-1)
        lo, hi = np.where(y_sq > radius ** 2, mid, lo), np.where(y_sq > radius ** 2, hi, mid)
    mu = np.exp(0.5 * (lo + hi))[..., None]
    ball = (c ** 2 * mu ** 2 * s / (1.0 + mu * s) ** 2).sum(-1)
    return np.sqrt(np.maximum(rest, 0.0) + np.where(outside, ball, 0.0))
