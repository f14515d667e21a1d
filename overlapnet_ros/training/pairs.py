"""
Training data of one sequence: the network input of every scan and labelled scan pairs.

``prepare_sequence`` writes a folder with ``inputs.npy`` ((S, C, H, W) float16, memory
mapped at training time), ``pairs.npz`` (``pairs`` (M, 2) current/reference indices,
``overlap`` (M,), ``yaw_deg`` (M,)) and ``meta.json``. Pairs are drawn balanced over overlap
bins: ground truth is computed for every pair of sensors within ``radius_m`` (and a sample
of farther ones, which cannot overlap), then each of ``n_bins`` overlap bins contributes
up to ``pairs_per_bin`` pairs.
"""

import json
from pathlib import Path

import numpy as np
from overlapnet_ros.core.geometry.poses import relative_yaw_deg
from overlapnet_ros.core.images.channels import stack_channels
from overlapnet_ros.core.images.ground_truth import GroundTruthConfig, sequence_pair_overlaps
from overlapnet_ros.core.images.projection import project, ProjectionConfig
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
    seed: int = 0


def candidate_pairs(poses: np.ndarray, config: PairSamplingConfig,
                    rng: np.random.Generator) -> np.ndarray:
    """Return pairs (i > j) whose sensors are within ``radius_m``, subsampled to the cap."""
    positions = poses[:, :3, 3]
    current, reference = np.tril_indices(len(poses), k=-1)
    near = np.linalg.norm(positions[current] - positions[reference], axis=1) <= config.radius_m
    pairs = np.stack([current[near], reference[near]], axis=1)
    if len(pairs) > config.max_candidates:
        pairs = pairs[np.sort(rng.choice(len(pairs), config.max_candidates, replace=False))]
    return pairs


def balance(overlap: np.ndarray, config: PairSamplingConfig,
            rng: np.random.Generator) -> np.ndarray:
    """Pick the indices of a subset with at most ``pairs_per_bin`` pairs per overlap bin."""
    bins = np.minimum((overlap * config.n_bins).astype(int), config.n_bins - 1)
    chosen = []
    for b in range(config.n_bins):
        members = np.flatnonzero(bins == b)
        take = min(len(members), config.pairs_per_bin)
        chosen.append(rng.choice(members, take, replace=False))
    return np.sort(np.concatenate(chosen))


def prepare_sequence(sequence, out_dir, channels=('range', 'normal'),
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
    first = stack_channels(project(sequence[0], projection), channels)
    inputs = np.lib.format.open_memmap(out / 'inputs.npy', mode='w+', dtype=np.float16,
                                       shape=(n,) + first.shape)
    for i in tqdm(range(n), desc='inputs', unit='scan'):
        inputs[i] = stack_channels(project(sequence[i], projection), channels)
    inputs.flush()

    pairs = candidate_pairs(sequence.poses, sampling, rng)
    with tqdm(total=len(pairs), desc='ground truth', unit='pair') as bar:
        overlap = sequence_pair_overlaps(sequence, sequence.poses, pairs, ground_truth,
                                         progress=bar.update, workers=workers)
    keep = balance(overlap, sampling, rng)
    n_far = int(sampling.far_fraction * len(keep))
    far_current = rng.integers(1, n, size=4 * n_far + 1)
    far_reference = rng.integers(0, far_current)
    distance = np.linalg.norm(sequence.poses[far_current, :3, 3]
                              - sequence.poses[far_reference, :3, 3], axis=1)
    far = np.stack([far_current, far_reference], 1)[distance > 2 * ground_truth.max_range_m]
    far = far[:n_far]
    pairs = np.concatenate([pairs[keep], far])
    overlap = np.concatenate([overlap[keep], np.zeros(len(far), np.float32)])
    yaw = relative_yaw_deg(sequence.poses[pairs[:, 0]], sequence.poses[pairs[:, 1]])
    np.savez_compressed(out / 'pairs.npz', pairs=pairs, overlap=overlap.astype(np.float32),
                        yaw_deg=yaw.astype(np.float32))
    histogram = np.histogram(overlap, bins=sampling.n_bins, range=(0, 1))[0]
    meta = {'scans': n, 'channels': list(channels), 'pairs': len(pairs),
            'overlap_histogram': histogram.tolist(), 'sampling': sampling.model_dump(),
            'projection': projection.model_dump(), 'ground_truth': ground_truth.model_dump()}
    (out / 'meta.json').write_text(json.dumps(meta, indent=2))
    return out
