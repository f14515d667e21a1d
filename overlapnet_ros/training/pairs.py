"""
Training data of one sequence: the network input of every scan and labelled scan pairs.

``prepare_sequence`` writes a folder with ``inputs.npy`` ((S, P, H, W) float16, memory
mapped at training time: range, normal and intensity planes, of which a model takes the
channels it uses, ``inputs.ScanInputs``), for a sequence with semantic labels
``classes.npy`` ((S, H, W) uint8 class of each pixel's point), ``poses.npy`` ((S, 4, 4)),
``pairs.npz`` (``pairs`` (M, 2)
current/reference indices, ``overlap`` (M,), ``yaw_deg`` (M,), ``kind`` (M,): 0 near, 1 far,
2 hard negative) and ``meta.json``. Pairs:

- near: ground truth is computed for pairs of sensors within ``radius_m``, revisits first
  (scans at least ``revisit_gap`` apart in the drive: same-direction, crossing and reverse
  revisits, rare among the neighbours of every scan), then balanced over ``n_bins`` overlap
  bins of at most ``pairs_per_bin`` pairs, revisits again first;
- far: a share of random pairs more than twice the ground truth's range apart (overlap 0);
- hard negatives: for a share of scans, the far scans (overlap 0) most alike by a cheap
  baseline descriptor (the range histogram of ``eval.baselines``' Roehling et al.), which a
  place recogniser most easily confuses with the scan.
"""

import json
from pathlib import Path

import numpy as np
from overlapnet_ros.core.geometry.poses import relative_yaw_deg
from overlapnet_ros.core.images.channels import pixel_owner, stack_channels
from overlapnet_ros.core.images.ground_truth import GroundTruthConfig, sequence_pair_overlaps
from overlapnet_ros.core.images.projection import project, ProjectionConfig
from overlapnet_ros.core.images.semantics import EMPTY_CLASS, label_classes, labelled_scan
from overlapnet_ros.training.inputs import STORED_CHANNELS
from pydantic import BaseModel, ConfigDict, Field
from tqdm import tqdm


class PairSamplingConfig(BaseModel):
    """How pairs of one sequence are chosen and labelled."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    radius_m: float = Field(40.0, gt=0, description='label every pair of sensors this close')
    max_candidates: int = Field(20000, gt=0, description='cap on labelled near pairs')
    n_bins: int = Field(10, ge=1, description='overlap bins for balancing')
    pairs_per_bin: int = Field(400, ge=1)
    far_fraction: float = Field(0.1, ge=0, le=1, description='share of zero-overlap far pairs')
    revisit_gap: int = Field(100, ge=1, description='scans apart to count as a revisit')
    revisit_share: float = Field(0.5, ge=0, le=1,
                                 description='share of candidates and of each bin for revisits')
    hard_fraction: float = Field(0.2, ge=0, le=1,
                                 description='hard negatives, as a share of the near pairs')
    hard_per_scan: int = Field(2, ge=1, description='hard negatives per chosen scan')
    seed: int = 0


def _prefer(first: np.ndarray, rest: np.ndarray, count: int, share: float,
            rng: np.random.Generator) -> np.ndarray:
    """Choose ``count`` of ``first`` and ``rest`` (index arrays), ``share`` of them from first."""
    count = min(count, len(first) + len(rest))
    take_first = min(len(first), max(int(round(share * count)), count - len(rest)))
    return np.concatenate([rng.choice(first, take_first, replace=False),
                           rng.choice(rest, count - take_first, replace=False)])


def candidate_pairs(poses: np.ndarray, config: PairSamplingConfig,
                    rng: np.random.Generator) -> np.ndarray:
    """Pairs (i > j) of sensors within ``radius_m``, revisits first, subsampled to the cap."""
    positions = poses[:, :3, 3]
    current, reference = np.tril_indices(len(poses), k=-1)
    near = np.linalg.norm(positions[current] - positions[reference], axis=1) <= config.radius_m
    pairs = np.stack([current[near], reference[near]], axis=1)
    revisit = pairs[:, 0] - pairs[:, 1] >= config.revisit_gap
    keep = _prefer(np.flatnonzero(revisit), np.flatnonzero(~revisit), config.max_candidates,
                   config.revisit_share, rng)
    return pairs[np.sort(keep)]


def balance(overlap: np.ndarray, config: PairSamplingConfig, rng: np.random.Generator,
            revisit: np.ndarray | None = None) -> np.ndarray:
    """
    Choose the indices of a subset with at most ``pairs_per_bin`` pairs per overlap bin.

    revisit: (M,) bool; within a bin, revisits fill up to ``revisit_share`` of it first.
    """
    bins = np.minimum((overlap * config.n_bins).astype(int), config.n_bins - 1)
    revisit = np.zeros(len(overlap), bool) if revisit is None else revisit
    chosen = []
    for b in range(config.n_bins):
        members = bins == b
        chosen.append(_prefer(np.flatnonzero(members & revisit),
                              np.flatnonzero(members & ~revisit), config.pairs_per_bin,
                              config.revisit_share, rng))
    return np.sort(np.concatenate(chosen)).astype(np.int64)


def range_histograms(inputs: np.ndarray, max_range_m: float = 50.0, bins: int = 40):
    """
    (S, bins) cumulative range histograms of the valid pixels of (S, C, H, W) inputs.

    The L1 distance of two is the Wasserstein distance of the range histograms (in bins),
    the histogram baseline's metric.
    """
    edges = np.linspace(0.0, max_range_m, bins + 1)
    out = np.zeros((len(inputs), bins))
    for i, image in enumerate(inputs):
        ranges = np.asarray(image[0], np.float32)
        out[i] = np.histogram(ranges[ranges > 0], bins=edges)[0]
    return np.cumsum(out / np.maximum(out.sum(axis=1, keepdims=True), 1.0), axis=1)


def hard_negatives(descriptors: np.ndarray, poses: np.ndarray, count: int, per_scan: int,
                   min_distance_m: float, rng: np.random.Generator) -> np.ndarray:
    """
    (M, 2) pairs of far-apart scans (overlap 0) that are nearest by descriptor (L1).

    ``count`` pairs in all: ``per_scan`` for each of ``count // per_scan`` random scans.
    """
    positions = poses[:, :3, 3]
    scans = rng.choice(len(poses), min(len(poses), max(count // per_scan, 1)), replace=False)
    pairs = []
    for i in scans:
        far = np.linalg.norm(positions - positions[i], axis=1) > min_distance_m
        if not far.any():
            continue
        distance = np.abs(descriptors - descriptors[i]).sum(axis=1)
        nearest = np.flatnonzero(far)[np.argsort(distance[far])[:per_scan]]
        pairs += [(max(i, j), min(i, j)) for j in nearest]
    return np.asarray(pairs, np.int64).reshape(-1, 2)[:count]


def class_image(points: np.ndarray, labels: np.ndarray, projection: ProjectionConfig):
    """(H, W) uint8 class (0-19) of the point each pixel keeps, EMPTY_CLASS where none."""
    owner = pixel_owner(points, projection)
    image = np.full(owner.shape, EMPTY_CLASS, np.uint8)
    image[owner >= 0] = label_classes(labels)[owner[owner >= 0]]
    return image


def prepare_sequence(sequence, out_dir, channels=STORED_CHANNELS,
                     sampling: PairSamplingConfig | None = None,
                     projection: ProjectionConfig | None = None,
                     ground_truth: GroundTruthConfig | None = None, workers: int = 1) -> Path:
    """Write the inputs and balanced, labelled pairs of a sequence with poses."""
    sampling = sampling or PairSamplingConfig()
    projection = projection or ProjectionConfig()
    ground_truth = ground_truth or GroundTruthConfig()
    if sequence.poses is None:
        raise ValueError('training pairs need a sequence with poses')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(sampling.seed)
    n = len(sequence)
    if 'semantic' in channels:
        raise ValueError('the semantic channel is not stored: classes.npy holds the labels')
    points, labels = labelled_scan(sequence, 0)
    first = stack_channels(project(points, projection), channels)
    inputs = np.lib.format.open_memmap(out / 'inputs.npy', mode='w+', dtype=np.float16,
                                       shape=(n,) + first.shape)
    classes = None if labels is None else np.lib.format.open_memmap(
        out / 'classes.npy', mode='w+', dtype=np.uint8, shape=(n,) + first.shape[1:])
    for i in tqdm(range(n), desc='inputs', unit='scan'):
        points, labels = labelled_scan(sequence, i)
        inputs[i] = stack_channels(project(points, projection), channels)
        if classes is not None:
            if labels is None:
                raise ValueError(f'scan {i} has no labels, unlike scan 0')
            classes[i] = class_image(points, labels, projection)
    inputs.flush()
    if classes is not None:
        classes.flush()

    np.save(out / 'poses.npy', np.asarray(sequence.poses, np.float64))
    pairs = candidate_pairs(sequence.poses, sampling, rng)
    with tqdm(total=len(pairs), desc='ground truth', unit='pair') as bar:
        overlap = sequence_pair_overlaps(sequence, sequence.poses, pairs, ground_truth,
                                         progress=bar.update, workers=workers)
    keep = balance(overlap, sampling, rng, pairs[:, 0] - pairs[:, 1] >= sampling.revisit_gap)
    n_far = int(sampling.far_fraction * len(keep))
    far_current = rng.integers(1, n, size=4 * n_far + 1)
    far_reference = rng.integers(0, far_current)
    distance = np.linalg.norm(sequence.poses[far_current, :3, 3]
                              - sequence.poses[far_reference, :3, 3], axis=1)
    far = np.stack([far_current, far_reference], 1)[distance > 2 * ground_truth.max_range_m]
    far = far[:n_far]
    hard = hard_negatives(range_histograms(inputs), sequence.poses,
                          int(sampling.hard_fraction * len(keep)), sampling.hard_per_scan,
                          2 * ground_truth.max_range_m, rng)
    pairs = np.concatenate([pairs[keep], far, hard])
    kind = np.repeat([0, 1, 2], [len(keep), len(far), len(hard)]).astype(np.int8)
    overlap = np.concatenate([overlap[keep], np.zeros(len(far) + len(hard), np.float32)])
    yaw = relative_yaw_deg(sequence.poses[pairs[:, 0]], sequence.poses[pairs[:, 1]])
    np.savez_compressed(out / 'pairs.npz', pairs=pairs, overlap=overlap.astype(np.float32),
                        yaw_deg=yaw.astype(np.float32), kind=kind)
    histogram = np.histogram(overlap, bins=sampling.n_bins, range=(0, 1))[0]
    meta = {'scans': n, 'channels': list(channels), 'labelled': classes is not None,
            'pairs': len(pairs),
            'pairs_by_kind': {'near': len(keep), 'far': len(far), 'hard_negative': len(hard)},
            'revisit_pairs': int((pairs[:len(keep), 0] - pairs[:len(keep), 1]
                                  >= sampling.revisit_gap).sum()),
            'overlap_histogram': histogram.tolist(), 'sampling': sampling.model_dump(),
            'projection': projection.model_dump(), 'ground_truth': ground_truth.model_dump()}
    (out / 'meta.json').write_text(json.dumps(meta, indent=2))
    return out
