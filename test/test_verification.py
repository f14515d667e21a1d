"""Yaw-seeded ICP verification on real KITTI scans."""

import time

import numpy as np
from overlapnet_ros.core.detection.loop_record import LoopClosure
from overlapnet_ros.core.detection.registration import QueryMap, translation_search
from overlapnet_ros.core.detection.verification import (VerificationConfig, Verifier, verify,
                                                        yaw_pose)
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.geometry.poses import relative_pose, relative_yaw_deg, yaw_deg
from overlapnet_ros.data.kitti import KittiSequence
import pytest


@pytest.fixture(scope='module')
def kitti(kitti_dir):
    return KittiSequence(kitti_dir)


@pytest.fixture(scope='module', params=['small_gicp', 'kiss_icp'])
def verifier(request):
    return Verifier(VerificationConfig(backend=request.param))


def _rotated_query(seq, yaw):
    """Scan 9 seen from a sensor turned by ``yaw`` degrees, with that sensor's true pose."""
    query = seq[9].copy()
    query[:, :3] = query[:, :3] @ yaw_pose(yaw)[:3, :3].T
    return query, seq.poses[9] @ yaw_pose(-yaw)


def _seed_only(verifier):
    """Return the same verifier without the yaw retry: each seed alone."""
    return Verifier(verifier.config.model_copy(update={'retry_yaw_offsets_deg': ()}))


def _mirrored(kitti):
    """Return scan 0 reflected: a street that is not this one (a reflection is not a motion)."""
    mirrored = kitti[0].copy()
    mirrored[:, 1] *= -1.0
    return mirrored


def _errors(truth, pose):
    err = lie.inverse(truth) @ pose
    return float(np.linalg.norm(err[:3, 3])), float(abs(yaw_deg(err)))


@pytest.mark.parametrize('yaw', [60, 120, 180])
def test_yaw_seeded_icp_recovers_turned_scans_where_identity_fails(kitti, verifier, yaw):
    """Scan 9 (6.7 m ahead of scan 0) turned by a known yaw, verified against scan 0."""
    query, pose_query = _rotated_query(kitti, yaw)
    candidate = kitti[0]
    truth = relative_pose(kitti.poses[0], pose_query)  # query in the candidate's frame
    predicted = float(relative_yaw_deg(pose_query, kitti.poses[0]))  # network convention
    identity = _seed_only(verifier).verify(query, candidate, 0.0)
    t_err, r_err = _errors(truth, identity.pose)
    print(f'yaw {yaw}: identity seed  -> {t_err:.2f} m, {r_err:.1f} deg, '
          f'fitness {identity.fitness:.2f}, {identity.reason}')
    assert not identity.accepted and (t_err > 1.0 or r_err > 10.0)
    for seed_error in (-5.0, 5.0):
        result = verifier.verify(query, candidate, predicted + seed_error)
        t_err, r_err = _errors(truth, result.pose)
        print(f'yaw {yaw}: seed {seed_error:+.0f} deg -> {t_err:.3f} m, {r_err:.2f} deg, '
              f'fitness {result.fitness:.2f}, rmse {result.rmse:.3f} m, '
              f'{1e3 * result.time_s:.0f} ms')
        assert result.accepted, result.reason
        assert t_err < 0.3 and r_err < 2.0
        assert result.fitness > 0.6 and result.rmse < verifier.config.max_rmse_m


@pytest.mark.parametrize('error, offset', [(180.0, 180.0), (-90.0, 90.0), (90.0, -90.0)])
def test_a_yaw_off_by_a_reverse_or_a_crossing_is_retried(kitti, verifier, error, offset):
    """The correlation head's reverse and crossing confusions: the retry's seed registers it."""
    query, pose_query = _rotated_query(kitti, 60)
    candidate = kitti[0]
    truth = relative_pose(kitti.poses[0], pose_query)
    seed = float(relative_yaw_deg(pose_query, kitti.poses[0])) + error
    once = _seed_only(verifier).verify(query, candidate, seed)
    assert not once.accepted and once.yaw_offset_deg == 0.0
    fresh = Verifier(verifier.config)
    assert fresh.config.retry_yaw_offsets_deg == (180.0, 90.0, -90.0)  # the defaults
    assert fresh.config.retry_registrations == 1  # the offset the translation search prefers
    retried = fresh.verify(query, candidate, seed)
    t_err, r_err = _errors(truth, retried.pose)
    print(f'seeded {error:+.0f} deg off: {once.reason} (fitness {once.fitness:.2f}, '
          f'{1e3 * once.time_s:.0f} ms), retried: {t_err:.3f} m, {r_err:.2f} deg, '
          f'fitness {retried.fitness:.2f}, {1e3 * retried.time_s:.0f} ms')
    assert retried.accepted and retried.yaw_offset_deg == offset
    assert t_err < 0.3 and r_err < 2.0
    assert (fresh.stats.verified, fresh.stats.accepted, fresh.stats.accepted_on_retry) == (1, 1, 1)
    # An initial guess (the same seed) is registered from that guess alone.
    guessed = fresh.verify(query, candidate, initial_guess=yaw_pose(-seed))
    assert not guessed.accepted and guessed.yaw_offset_deg == 0.0
    # A wrong place stays rejected, from every offset too, and counts once.
    every = Verifier(verifier.config.model_copy(update={'retry_registrations': 3}))
    wrong = every.verify(query, _mirrored(kitti), seed)
    assert not wrong.accepted and wrong.yaw_offset_deg in (180.0, 90.0, -90.0)
    assert (every.stats.verified, every.stats.rejected_fitness) == (1, 1)


def test_the_translation_search_agrees_best_at_the_true_yaw(kitti):
    """The retry's order: the occupancy agreement of each yaw seed, highest at the truth."""
    config = VerificationConfig()
    query, pose_query = _rotated_query(kitti, 60)
    true_yaw = float(relative_yaw_deg(pose_query, kitti.poses[0]))
    target = QueryMap(query, config)
    candidate = Verifier(config).prepare_scan(kitti[0]).astype(np.float64)
    agreement = {}
    for error in (0.0, 180.0, 90.0, -90.0):
        moving = lie.inverse(yaw_pose(-(true_yaw + error)))
        shifted, agreement[error] = translation_search(candidate, target, moving, config)
        assert np.allclose(shifted[:3, :3], moving[:3, :3])  # a shift in x-y only
        assert np.allclose(shifted[2, 3], moving[2, 3])
    print('agreement by yaw error:', agreement)
    assert agreement[0.0] > 1.3 * max(agreement[e] for e in (180.0, 90.0, -90.0))


def test_refine_polishes_a_close_guess_and_rejects_a_wrong_one(kitti, verifier):
    """Refine (a followed loop): the finest stage alone, from a guess 0.5 m and 2 deg off."""
    query, pose_query = _rotated_query(kitti, 120)
    truth = relative_pose(kitti.poses[0], pose_query)
    close = truth @ yaw_pose(2.0)
    close[:2, 3] += 0.4, -0.3
    full = verifier.verify(query, kitti[0], 0.0, initial_guess=close)
    refined = verifier.verify(query, kitti[0], 0.0, initial_guess=close, refine=True)
    print(f'refine: {_errors(truth, refined.pose)}, {1e3 * refined.time_s:.0f} ms; '
          f'full: {_errors(truth, full.pose)}, {1e3 * full.time_s:.0f} ms')
    assert refined.accepted and full.accepted
    t_err, r_err = _errors(truth, refined.pose)
    assert t_err < 0.1 and r_err < 0.5
    wrong = verifier.verify(query, kitti[0], 0.0, initial_guess=truth @ yaw_pose(90.0),
                            refine=True)
    assert not wrong.accepted


def test_covariance_is_ros_ordered_floored_and_fits_the_loop_record(kitti, verifier):
    result = verifier.verify(kitti[5], kitti[0],
                             float(relative_yaw_deg(kitti.poses[5], kitti.poses[0])))
    assert result.accepted
    cov = result.covariance_ros
    floor = np.asarray(verifier.config.min_sigmas) ** 2
    assert np.all(np.diag(cov) >= floor) and np.linalg.eigvalsh(cov).min() > 0
    eq13 = np.sqrt(np.diag(cov) - floor)
    print('eq. 13 loop sigmas (mm, mdeg):', np.round(1e3 * eq13[:3], 2),
          np.round(1e3 * np.degrees(eq13[3:]), 2))
    # Point-to-point residuals of ~0.2 m over thousands of points: millimetres.
    assert np.all((eq13[:3] > 1e-4) & (eq13[:3] < 2e-2))
    # Rotation is much better determined than translation in rad vs m for a 100 m scan.
    assert eq13[3:].max() < eq13[:3].min()
    record = LoopClosure(t_query=kitti.timestamps[5], t_match=kitti.timestamps[0], overlap=0.9,
                         yaw_deg=0.0, fitness=result.fitness, pose=result.pose, cov=cov)
    np.testing.assert_allclose(LoopClosure.from_array(record.to_array()).cov, cov)


def test_wrong_places_are_rejected_and_counted(kitti):
    verifier = Verifier()
    mirrored = _mirrored(kitti)
    far = kitti[0].copy()
    far[:, 0] += 40.0  # the same street, 40 m away: beyond the translation search
    for candidate in (mirrored, far):
        result = verifier.verify(kitti[9], candidate, 0.0)
        assert not result.accepted and result.reason == 'fitness' and result.fitness < 0.4
    few = verifier.verify(kitti[9], kitti[0][:5], 0.0)
    assert not few.accepted and few.reason == 'too_few_points'
    assert verifier.stats.verified == 3 and verifier.stats.rejected_fitness == 2
    assert verifier.stats.rejected_too_few_points == 1 and verifier.stats.accepted == 0


def test_stored_clouds_are_compact_and_idempotent(kitti, verifier):
    prepared = verifier.prepare_scan(kitti[0])
    assert prepared.dtype == np.float16 and prepared.nbytes < 45_000  # 0.75 m voxels
    again = verifier.prepare_scan(prepared)
    assert {tuple(p) for p in again.tolist()} == {tuple(p) for p in prepared.tolist()}
    yaw = float(relative_yaw_deg(kitti.poses[9], kitti.poses[0]))
    start = time.perf_counter()
    result = verifier.verify(kitti[9], prepared, yaw)
    elapsed = time.perf_counter() - start
    print(f'verification against a stored candidate: {1e3 * elapsed:.0f} ms, '
          f'{len(prepared)} points, {prepared.nbytes / 1e3:.1f} kB')
    t_err, r_err = _errors(relative_pose(kitti.poses[0], kitti.poses[9]), result.pose)
    assert result.accepted and t_err < 0.3 and r_err < 2.0


def _decision_pairs(kitti, kitti_dir):
    """(name, query, candidate, seed yaw, true pose or None): loops, borderline, wrong places."""
    other = {s: KittiSequence(kitti_dir.parent / s) for s in ('01', '02', '04', '05', '06',
                                                              '07', '08')}
    pairs = [(f'00 {q}-{c}', kitti[q], kitti[c],
              float(relative_yaw_deg(kitti.poses[q], kitti.poses[c])),
              relative_pose(kitti.poses[c], kitti.poses[q]))
             for q, c in ((3, 0), (9, 0), (9, 5), (8, 1))]
    query, pose_query = _rotated_query(kitti, 120)
    pairs.append(('00 9-0 turned', query, kitti[0],
                  float(relative_yaw_deg(pose_query, kitti.poses[0])),
                  relative_pose(kitti.poses[0], pose_query)))
    for s in ('01', '02', '04'):  # frames 9 and 0, 8.9-13.6 m apart: fitness 0.4-0.7
        seq = other[s]
        pairs.append((f'{s} 9-0', seq[2], seq[0],
                      float(relative_yaw_deg(seq.poses[2], seq.poses[0])),
                      relative_pose(seq.poses[0], seq.poses[2])))
    pairs.append(('mirrored', kitti[9], _mirrored(kitti), 0.0, None))
    for a, b in (('01', '02'), ('05', '06'), ('07', '08')):
        pairs.append((f'{a} vs {b}', other[a][0], other[b][0], 0.0, None))
    return pairs


@pytest.mark.parametrize('backend', ['small_gicp', 'kiss_icp'])
def test_stored_clouds_give_the_decisions_and_poses_of_full_resolution_ones(kitti, kitti_dir,
                                                                            backend):
    """Default stored clouds (0.75 m, float16) vs the full 0.25 m float32 ones, real scans."""
    full = Verifier(VerificationConfig(backend=backend, candidate_voxel_m=0.25,
                                       candidate_dtype='float32'))
    stored = Verifier(VerificationConfig(backend=backend))
    accepted = 0
    for name, query, candidate, yaw, truth in _decision_pairs(kitti, kitti_dir):
        big, small = full.prepare_scan(candidate), stored.prepare_scan(candidate)
        a, b = full.verify(query, big, yaw), stored.verify(query, small, yaw)
        t_diff = float(np.linalg.norm(a.pose[:3, 3] - b.pose[:3, 3]))
        r_diff = float(abs(yaw_deg(lie.inverse(a.pose) @ b.pose)))
        print(f'{backend} {name:14s} full {big.nbytes / 1e3:3.0f} kB: {a.reason:8s} fitness '
              f'{a.fitness:.2f} | stored {small.nbytes / 1e3:2.0f} kB: {b.reason:8s} fitness '
              f'{b.fitness:.2f} | pose {1e2 * t_diff:.2f} cm, {r_diff:.3f} deg')
        for result in (a, b):  # whatever is accepted is a true loop, and right
            assert not result.accepted or (truth is not None
                                           and _errors(truth, result.pose)[0] < 0.3), name
        reach = stored.config.translation_search_m + stored.config.stage_max_correspondence_m[0]
        if truth is not None and np.linalg.norm(truth[:2, 3]) > reach:
            continue  # 02: 13.6 m apart, beyond the search + ICP's first step (13 m)
        assert a.accepted == b.accepted and a.reason == b.reason, name
        if a.accepted:
            accepted += 1
            assert t_diff < 0.03 and r_diff < 0.1, name
            assert abs(a.fitness - b.fitness) < 0.03 and abs(a.rmse - b.rmse) < 0.01, name
    assert accepted == 7  # every true loop within reach; no wrong place


def test_module_level_verify_on_a_near_pair(kitti):
    """Scans 3 and 0 are 2 m apart with 0.3 deg of yaw: a zero-yaw seed is enough."""
    result = verify(kitti[3], kitti[0])
    t_err, r_err = _errors(relative_pose(kitti.poses[0], kitti.poses[3]), result.pose)
    assert result.accepted and t_err < 0.1 and r_err < 0.5


def test_stage_lists_must_agree():
    with pytest.raises(ValueError):
        VerificationConfig(stage_voxels_m=(1.0, 0.5), stage_kernels=(1.0,))


def test_verification_in_a_worker_process_gives_the_same_result(kitti_dir):
    """The node's ICP child process: the same pose, fitness and decision, stats kept here."""
    from overlapnet_ros.core.detection.verification import make_verifier, ProcessVerifier
    kitti = KittiSequence(kitti_dir)
    here = make_verifier(VerificationConfig())
    child = make_verifier(VerificationConfig(worker_process=True))
    assert isinstance(child, ProcessVerifier)
    try:
        for query, match in ((5, 2), (9, 0)):
            stored = here.prepare_scan(kitti[match])
            a = here.verify(kitti[query], stored, 3.0)
            b = child.verify(kitti[query], stored, 3.0)
            assert (a.accepted, a.reason) == (b.accepted, b.reason)
            np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)
            assert b.fitness == pytest.approx(a.fitness, abs=1e-9)
        assert child.stats.verified == 2 and child.stats.accepted == here.stats.accepted
        with pytest.raises(RuntimeError, match='verification process: '):
            child.verify(np.zeros((0, 2)), stored)
    finally:
        child.close()


@pytest.mark.parametrize('worker_process', [False, True])
def test_a_query_key_shares_the_query_map_across_candidates(kitti, worker_process):
    """Scan 9 against 0, 2 and 5 under one key: each result that of a fresh verification."""
    from overlapnet_ros.core.detection.verification import make_verifier
    fresh = Verifier(VerificationConfig())
    keyed = make_verifier(VerificationConfig(worker_process=worker_process))
    try:
        for match in (0, 2, 5):
            stored = fresh.prepare_scan(kitti[match])
            a = fresh.verify(kitti[9], stored, 0.0)
            b = keyed.verify(kitti[9] if match == 0 else None, stored, 0.0, query_key=9)
            assert (a.accepted, a.reason) == (b.accepted, b.reason) == (True, 'accepted')
            np.testing.assert_allclose(b.pose, a.pose, atol=1e-9)
            assert b.fitness == pytest.approx(a.fitness, abs=1e-9)
            assert b.rmse == pytest.approx(a.rmse, abs=1e-9)
        # A new key is a new query: it needs its points, and says so without them.
        with pytest.raises((ValueError, RuntimeError), match='no query points.*key 3'):
            keyed.verify(None, stored, 0.0, query_key=3)
        near = keyed.verify(kitti[3], fresh.prepare_scan(kitti[0]), 0.0, query_key=3)
        t_err, _ = _errors(relative_pose(kitti.poses[0], kitti.poses[3]), near.pose)
        assert near.accepted and t_err < 0.1
    finally:
        getattr(keyed, 'close', lambda: None)()
