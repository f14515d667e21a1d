"""
Retrieval validation during training: the evaluation protocol on a held-out drive.

Balanced pairs hide what a user sees: with a database of a whole drive, a query is only
answered right when its true loop outscores every look-alike elsewhere (issue 9: pair PR-AUC
0.88 went with chance-level retrieval). So a validation folder also gets ``retrieval.npz``
(``prepare_retrieval``): every ``query_stride``-th scan is a query; its database is every
scan at least ``exclude_recent`` older, thinned to ``max_candidates`` evenly by index (as
``overlapnet evaluate`` does); ground truth (eq. 3) is computed for the candidates within
``radius_m`` and is 0 beyond (no overlap is possible past twice the ground truth's range;
between ``radius_m`` and that, a pair over the loop threshold is rare and counts as a
non-loop). ``retrieval_metrics`` then scores the model's best candidate per query: AUC,
F1max and recall@1 as ``eval.metrics`` computes them, and the yaw error over true loops;
with a descriptor head also the descriptor alone (cosine) and the two-stage search
(descriptor top 25, then the overlap head). ``retrieval_detector_recall_at_1`` scores what
the node would verify first without a prior, with the shipped ``SelectorConfig``: the
candidate ``rank_candidates`` puts first (descriptor shortlist, overlap + weight x cosine,
``min_overlap``), counted only if it is a true loop, over the queries with one. A model
whose overlaps shift down loses here and not in the ranking metrics (a head tuned on mined
negatives did: 0.905 to 0.75 here while its recall@1 rose, MODEL_CARD.md).
"""

import math

import numpy as np
from overlapnet_ros.core.detection.selector import rank_candidates, SelectorConfig
from overlapnet_ros.core.geometry.poses import relative_yaw_deg, wrap_deg
from overlapnet_ros.core.images.ground_truth import GroundTruthConfig, sequence_pair_overlaps
from overlapnet_ros.core.network.inference import FastOverlapNet
from overlapnet_ros.eval.metrics import summarise
from overlapnet_ros.eval.ranking import two_stage_k
from pydantic import BaseModel, ConfigDict, Field
import torch

EMBED_BATCH = 16
DETECTOR = SelectorConfig()  # the node's shipped ranking, for retrieval_detector_recall_at_1
TWO_STAGE_K = two_stage_k(DETECTOR)  # candidates the heads score in the two-stage method


class RetrievalConfig(BaseModel):
    """The retrieval protocol of a validation drive (``overlapnet evaluate``'s defaults)."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    query_stride: int = Field(10, ge=1)
    exclude_recent: int = Field(100, ge=0)
    max_candidates: int = Field(200, ge=1)
    radius_m: float = Field(50.0, gt=0, description='ground truth within; 0 beyond')
    loop_overlap: float = Field(0.3, ge=0, le=1)


def retrieval_database(n_scans: int, config: RetrievalConfig):
    """Return the queries (Q,) and, per query, their thinned candidate scan indices."""
    queries = np.arange(config.exclude_recent + 1, n_scans, config.query_stride)
    databases = []
    for q in queries:
        candidates = np.arange(0, q - config.exclude_recent)
        if len(candidates) > config.max_candidates:
            candidates = candidates[::math.ceil(len(candidates) / config.max_candidates)]
        databases.append(candidates)
    return queries, databases


def prepare_retrieval(sequence, out_dir, config: RetrievalConfig | None = None,
                      ground_truth: GroundTruthConfig | None = None, workers: int = 1):
    """Write ``retrieval.npz``: queries, candidates and their ground-truth overlaps."""
    config = config or RetrievalConfig()
    ground_truth = ground_truth or GroundTruthConfig()
    poses = np.asarray(sequence.poses)
    queries, databases = retrieval_database(len(sequence), config)
    pairs = []
    for q, candidates in zip(queries, databases):
        near = np.linalg.norm(poses[candidates, :3, 3] - poses[q, :3, 3], axis=1)
        pairs += [(q, j) for j in candidates[near <= config.radius_m]]
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    overlap = sequence_pair_overlaps(sequence, poses, pairs, ground_truth, workers=workers)
    np.savez_compressed(f'{out_dir}/retrieval.npz', pairs=pairs, overlap=overlap,
                        config=np.array(config.model_dump_json()))


def _embed_all(fast: FastOverlapNet, inputs) -> torch.Tensor:
    out = [fast.embed(np.asarray(inputs[start:start + EMBED_BATCH], np.float32))
           for start in range(0, len(inputs), EMBED_BATCH)]
    return torch.cat(out)


@torch.no_grad()
def retrieval_metrics(model, inputs, poses, truth: dict) -> dict:
    """
    Score a model by retrieval over one prepared validation drive (see the module doc).

    inputs: (S, C, H, W) memory map; poses: (S, 4, 4); truth: the arrays of
    ``retrieval.npz``. Returns retrieval_auc, retrieval_f1max, retrieval_recall_at_1,
    retrieval_queries_with_loop and retrieval_yaw_error_{mean,median}_deg.
    """
    config = RetrievalConfig.model_validate_json(str(truth['config']))
    was_training = model.training
    model.eval()
    fast = FastOverlapNet(model)
    features = _embed_all(fast, inputs)
    known = {(int(q), int(j)): float(o) for (q, j), o in zip(truth['pairs'], truth['overlap'])}
    descriptors = model.describe(features) if model.has_descriptor else None
    queries, databases = retrieval_database(len(inputs), config)
    methods = ('heads', 'descriptor', 'two_stage') if descriptors is not None else ('heads',)
    scores = {m: np.full(len(queries), np.nan) for m in methods}
    first_hit = {m: np.full(len(queries), np.inf) for m in methods}
    has_loop = np.zeros(len(queries), bool)
    accepted = np.zeros(len(queries), bool)
    yaw_errors = []
    for k, (q, candidates) in enumerate(zip(queries, databases)):
        overlap, yaw = fast.overlap_and_yaw(features[q], features[candidates])
        gt = np.array([known.get((int(q), int(j)), 0.0) for j in candidates])
        loop = gt > config.loop_overlap
        has_loop[k] = bool(loop.any())
        ranked = {'heads': (np.argsort(-overlap, kind='stable'), overlap)}
        similarity = None
        if descriptors is not None:
            similarity = (descriptors[candidates] @ descriptors[q]).numpy()
            by_descriptor = np.argsort(-similarity, kind='stable')
            top = by_descriptor[:TWO_STAGE_K]
            two_stage = top[np.argsort(-overlap[top], kind='stable')]
            ranked['descriptor'] = (by_descriptor, similarity)
            ranked['two_stage'] = (np.concatenate([two_stage, by_descriptor[TWO_STAGE_K:]]),
                                   overlap)
        accepted[k] = loop.any() and _detector_first_is_loop(overlap, similarity, loop)
        for method, (order, score) in ranked.items():
            scores[method][k] = score[order[0]]
            hits = np.flatnonzero(loop[order])
            if len(hits):
                first_hit[method][k] = hits[0] + 1
        if loop.any():
            true_yaw = relative_yaw_deg(poses[q][None], poses[candidates[loop]])
            yaw_errors.append(np.abs(wrap_deg(yaw[loop] - true_yaw)))
    model.train(was_training)
    errors = np.concatenate(yaw_errors) if yaw_errors else np.zeros(0)
    out = {'retrieval_queries_with_loop': int(has_loop.sum()),
           'retrieval_detector_recall_at_1': (float(accepted[has_loop].mean())
                                              if has_loop.any() else None),
           'retrieval_yaw_error_mean_deg': float(errors.mean()) if len(errors) else None,
           'retrieval_yaw_error_median_deg': float(np.median(errors)) if len(errors) else None}
    for method in methods:
        result = summarise(scores[method], first_hit[method], has_loop, (1,))
        prefix = 'retrieval' if method == 'heads' else f'retrieval_{method}'
        out |= {f'{prefix}_auc': result['auc'], f'{prefix}_f1max': result['f1max'],
                f'{prefix}_recall_at_1': result['recall_at_n'][0]}
    return out


def _detector_first_is_loop(overlap, similarity, loop) -> bool:
    """Whether the node's first candidate (no prior, shipped SelectorConfig) is a true loop."""
    rows = np.arange(len(overlap))
    if similarity is not None:
        rows = np.argsort(-similarity, kind='stable')[:TWO_STAGE_K]
    ranked = rank_candidates(overlap[rows], None, 'best_overlap', DETECTOR.top_k,
                             DETECTOR.min_overlap,
                             None if similarity is None else similarity[rows],
                             DETECTOR.descriptor_weight)
    return bool(len(ranked)) and bool(loop[rows[ranked[0]]])
