"""
Other models scored in the same evaluation run as the main one (``EvaluationConfig.compare``).

Each compared checkpoint gets its own scoring pass over the same scans and queries, with
exactly the main pass's candidates, the main pass's odometry (so the prior gate is the
same) and, for a model with the semantic channel, the sequence's labels. Its rankings join
the main ones as ``<method>@<name>`` (e.g. ``ours_no_prior@all_cues``), scored against the
same ground truth; its yaw errors and overlap error are taken over the same pairs.
"""

import numpy as np
from overlapnet_ros.eval.ranking import add_prior, rank_ours, rank_two_stage, two_stage_k
from overlapnet_ros.eval.scoring import detector_for_evaluation, score_sequence, ScoringSelector


def score_compared(pipeline) -> dict:
    """Run one scoring pass per compared checkpoint; name -> ScoringPass with the prior."""
    from overlapnet_ros.core.network.checkpoint import load_checkpoint, weights_path
    main, config = pipeline.scoring, pipeline.config
    passes = {}
    for name, weights in config.compare.items():
        model = load_checkpoint(weights_path(weights))
        no_odometry = config.model_copy(update={'odometry': 'drift'})  # odometry: the main's
        detector, _ = detector_for_evaluation(pipeline.detector_config, no_odometry,
                                              pipeline.queries, model)
        # Exactly the main pass's candidates: its cache may lack scans the odometry refused,
        # which would thin the databases differently.
        detector.selector = ScoringSelector(
            config.exclude_recent, pipeline.queries,
            fixed={int(q): c for q, c in zip(main.queries, main.candidates)})
        scoring = score_sequence(detector, pipeline.sequence, pipeline.queries, {},
                                 config.progress)
        detector.close()
        scoring.poses, scoring.covariances = main.poses, main.covariances
        scoring.pose_covariances_ros = main.pose_covariances_ros
        add_prior(scoring, pipeline.selector)
        passes[name] = scoring
    return passes


def compared_rankings(passes: dict, selector, n_keep: int, used) -> dict:
    """Rankings of every compared pass, named ``<method>@<name>`` (used: the node's selector)."""
    out = {}
    for name, scoring in passes.items():
        rankings = rank_ours(scoring, selector, n_keep)
        if scoring.model_descriptors is not None:
            rankings.update(rank_two_stage(scoring, two_stage_k(used), n_keep, [],
                                           used.descriptor_weight))
        out.update({f'{method}@{name}': r for method, r in rankings.items()})
    return out


def overlap_error(scoring, truth) -> dict:
    """Mean absolute error of the predicted overlaps over every pair with computed GT."""
    errors = []
    for q, cand, overlap in zip(scoring.queries, scoring.candidates, scoring.overlaps):
        gt = truth.lookup(q, cand)
        known = np.isfinite(gt)
        errors.append(np.abs(np.asarray(overlap)[known] - gt[known]))
    errors = np.concatenate(errors) if errors else np.zeros(0)
    return {'pairs': int(len(errors)),
            'mae': float(errors.mean()) if len(errors) else None}
