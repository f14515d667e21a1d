"""
30 % false loop records into the pose graph: random ones and groups that agree with each other.

The route and drift are test_pose_graph's (four laps of a 40 m square, true loops every 5 m
against lap 1). False records are added until they make 30 % of all: half in groups of 7
consecutive queries all matched to the place a fixed distance further along lap 1, with the
relative pose of the true place (a repetitive street: the group is mutually consistent, the
hard case for per-loop tests), half random (any query, any older node, a small pose).
In the hard variant each lap starts with such a group, shifted only 2-4 m (within the
odometry drift), while the detector misses the true revisits of the first 35 m.
"""

import numpy as np
from overlapnet_ros.core.geometry import lie
from overlapnet_ros.core.mapping.trajectory import ate_rmse
import pytest
from test_pose_graph import drifted, DT, run, square_route, true_loops

GROUP = 7


def scenario(seed, hard=False, shifts=(8, 25), share=0.3):
    """(gt, odometry, true loops, false loops) as in the module docstring."""
    rng = np.random.default_rng(seed)
    gt, per_lap = square_route()
    odometry = drifted(gt, rng)
    loops = true_loops(gt, per_lap, rng)
    n_false = int(round(share * len(loops) / (1 - share)))
    starts = rng.choice(np.arange(per_lap, len(gt) - GROUP * 5, 40), n_false // 2 // GROUP,
                        replace=False)
    if hard:
        starts = np.arange(per_lap, len(gt), per_lap)
        loops = [loop for loop in loops if loop[0] % per_lap >= 5 * GROUP]
    false = []
    for start in starts:
        shift = int(rng.integers(*shifts)) * int(rng.choice([-1, 1]))
        for j in range(GROUP):
            query = int(start + 5 * j + 2)
            false.append((query, (query % per_lap + shift) % per_lap,
                          lie.inverse(gt[query % per_lap]) @ gt[query]))
    while len(false) < n_false:
        query = int(rng.integers(per_lap, len(gt)))
        rel = np.eye(4)
        rel[:3, 3] = rng.normal(0, 1.0, 3) * (1, 1, 0.1)
        c, s = np.cos(yaw := rng.normal(0, 0.2)), np.sin(yaw)
        rel[:2, :2] = [[c, -s], [s, c]]
        false.append((query, int(rng.integers(0, query - 50)), rel))
    return gt, odometry, loops, false


def outcome(seed, hard, consistency, shifts=(8, 25)):
    """(ATE ratio mixed / all-correct, false rejected, false, true rejected)."""
    gt, odometry, loops, false = scenario(seed, hard, shifts)
    correct = run(odometry, loops, loop_consistency=consistency)
    mixed = run(odometry, loops + false, loop_consistency=consistency)
    rejected = {(round(r.record.t_query / DT), round(r.record.t_match / DT))
                for r in mixed.rejected}
    wrong = {(q, m) for q, m, _ in false}
    ratio = ate_rmse(mixed.poses(), gt) / ate_rmse(correct.poses(), gt)
    true_rejected = len(rejected & {(q, m) for q, m, _ in loops})
    print(f'  seed {seed} {consistency:4s}: {len(loops)} true + {len(false)} false, ATE ratio '
          f'{ratio:.2f}, false rejected {len(rejected & wrong)}/{len(wrong)}, true rejected '
          f'{true_rejected}')
    return ratio, len(rejected & wrong), len(wrong), true_rejected


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_thirty_percent_false_loops_are_rejected(seed):
    ratio, rejected, false, true_rejected = outcome(seed, False, 'pcm')
    assert ratio <= 1.5
    assert rejected >= 0.95 * false
    assert true_rejected <= 2


def test_consistent_groups_that_come_first_pcm_against_chi_square_alone():
    print()
    results = {mode: [outcome(seed, True, mode, shifts=(2, 5)) for seed in range(5)]
               for mode in ('pcm', 'none')}
    for mode, rows in results.items():
        ratios = [r[0] for r in rows]
        share = sum(r[1] for r in rows) / sum(r[2] for r in rows)
        print(f'{mode}: ATE ratio per seed {np.round(ratios, 2).tolist()}, false rejected '
              f'{100 * share:.1f} %')
    pcm, alone = results['pcm'], results['none']
    assert sum(r[1] for r in pcm) >= 0.95 * sum(r[2] for r in pcm)
    # All five pass here; with another draw of the same kind of scene one seed of five kept
    # a 2 m-shifted group (ATE ratio 3.8): the true revisits that contradict it were no more
    # than the group, and the farther ones agree with it within the drift. PCM's limit.
    assert sum(r[0] <= 1.5 for r in pcm) >= 4
    assert sum(r[0] <= 1.5 for r in alone) <= 1
