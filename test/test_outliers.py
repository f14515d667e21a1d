"""The pose graph's chi-square tests: the gate's chain covariance against Monte Carlo."""

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.gtsam_tangent import adjoint
from overlapnet_ros.core.mapping.outliers import (chain_covariance, chi2_threshold, gate_chi2,
                                                  residual_chi2)
import pytest

N_STEPS = 12
N_SAMPLES = 20000


def _chain(rng):
    """Odometry along a curve, step covariances (GTSAM order) and their running sums."""
    steps = lie.exp(np.tile([1.0, 0.1, 0.02, 0.01, -0.02, 0.15], (N_STEPS, 1)))
    odometry = np.concatenate([lie.exp(np.array([[5.0, -3.0, 1.0, 0.1, 0.2, 0.7]])),
                               np.zeros((N_STEPS, 4, 4))])
    sigmas = np.array([0.01, 0.03, 0.01, 0.004, 0.002, 0.006])  # GTSAM: rotation first
    step_covs = np.zeros((N_STEPS + 1, 6, 6))
    sums = np.zeros((N_STEPS + 1, 6, 6))
    for k in range(1, N_STEPS + 1):
        odometry[k] = odometry[k - 1] @ steps[k - 1]
        root = np.diag(sigmas) @ rng.normal(0, 1, (6, 6)) / np.sqrt(6)
        step_covs[k] = root @ root.T
        sums[k] = sums[k - 1] + lie.transport(step_covs[k], adjoint(odometry[k]))
    return odometry, step_covs, sums


def _sampled_relative(odometry, step_covs, lo, hi, rng):
    """(S, 4, 4) samples of T_lo^-1 T_hi with every step perturbed on the right."""
    chain = np.broadcast_to(np.eye(4), (N_SAMPLES, 4, 4))
    for k in range(lo + 1, hi + 1):
        eps = rng.multivariate_normal(np.zeros(6), step_covs[k], N_SAMPLES)
        step = lie.inverse(odometry[k - 1]) @ odometry[k]
        chain = chain @ step @ lie.exp(lie.from_gtsam_order(eps))
    return chain


@pytest.mark.parametrize('reverse', [False, True])
def test_chain_covariance_matches_monte_carlo(reverse):
    rng = np.random.default_rng(0)
    odometry, step_covs, sums = _chain(rng)
    lo, hi = 3, 10
    samples = _sampled_relative(odometry, step_covs, lo, hi, rng)
    mean = lie.inverse(odometry[lo]) @ odometry[hi]
    if reverse:  # loop from the later node to the earlier one: the inverse chain
        mean, samples = lie.inverse(mean), lie.inverse(samples)
        match, query = hi, lo
    else:
        match, query = lo, hi
    errors = lie.to_gtsam_order(lie.log(lie.inverse(mean)[None] @ samples))
    predicted = chain_covariance(odometry, sums, match, query)
    np.testing.assert_allclose(np.cov(errors.T), predicted, atol=0.04 * np.abs(predicted).max())
    # Reversing a chain changes its covariance: the rotation's lever arm moves to the other end.
    other = chain_covariance(odometry, sums, query, match)
    assert np.abs(other - predicted).max() > 0.2 * np.abs(predicted).max()


def test_chi2_statistics_and_threshold():
    assert chi2_threshold(0.999) == pytest.approx(22.457744484825323, rel=1e-12)
    err = np.array([1.0, 2.0, 0.0, 0.0, 0.0, -1.0])
    assert residual_chi2(err, np.diag([4.0] * 6)) == pytest.approx(24.0)
    cov = np.diag([0.5] * 6)
    assert gate_chi2(err, cov, cov) == pytest.approx(6.0)


def test_chain_covariances_of_many_pairs_match_one_at_a_time():
    from overlapnet_ros.core.mapping.outliers import chain_covariances
    rng = np.random.default_rng(5)
    n = 30
    odometry = np.tile(np.eye(4), (n, 1, 1))
    sums = np.zeros((n, 6, 6))
    for k in range(1, n):
        step = lie.exp(rng.normal(0, 0.2, 6))
        odometry[k] = odometry[k - 1] @ step
        a = rng.normal(size=(6, 6))
        sums[k] = sums[k - 1] + a @ a.T * 1e-3
    match, query = rng.integers(0, n, 50), rng.integers(0, n, 50)
    batch = chain_covariances(odometry, sums, match, query)
    for k, (m, q) in enumerate(zip(match, query)):
        np.testing.assert_allclose(batch[k], chain_covariance(odometry, sums, m, q),
                                   atol=1e-12)
