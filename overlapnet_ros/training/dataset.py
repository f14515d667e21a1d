"""
Labelled scan pairs of prepared sequence folders as a torch Dataset, with augmentation.

A prepared folder is what ``pairs.prepare_sequence`` writes: ``inputs.npy`` (memory mapped,
opened lazily in each worker process), ``pairs.npz``, ``poses.npy`` and ``meta.json``.
Sample ``i`` is the pair's current (left) and reference (right) inputs, its overlap / yaw
labels, and where the two scans come from (folder number, scan indices, sensor positions),
so a training step can label the cross pairs of a batch it knows to be disjoint.

Yaw augmentation turns the reference sensor about its z axis by a whole number of
``roll_step_columns`` columns, uniform over +-``max_roll_deg``: a sensor turned by +theta
sees the scene theta W / 360 columns to the right (``core.network.yaw_bins``), so its image
is the stored one rolled right by that many columns with its normal vectors rotated by
-theta (normals live in the sensor frame), and its label is ``wrap(yaw_deg + theta)``.
Range, intensity and semantics do not change; the overlap label does not either (the same
points, seen from the same place). The circular network's labels are exact at any column
(0.4 degrees); the paper network's one-degree bins made its yaw head unable to follow large
turns (its features move one bin per 2 columns, 0.8 degrees).

Sensor augmentation (``SensorAugmentConfig``), drawn independently for each scan of a pair:
range noise, dead beams (rows emptied), a blocked azimuth sector (columns emptied) and
random pixel dropout; the effects real scans show and the simulator does not.
"""

import json
from pathlib import Path

import numpy as np
from overlapnet_ros.core.geometry.poses import wrap_deg
from overlapnet_ros.core.images.channels import (CHANNEL_WIDTHS, DEFAULT_CHANNELS, EMPTY,
                                                 SemanticPCA)
from overlapnet_ros.training.inputs import ScanInputs, semantic_table
from pydantic import BaseModel, ConfigDict, Field
import torch
from torch.utils.data import Dataset, DistributedSampler


class SensorAugmentConfig(BaseModel):
    """Sensor effects added to each training scan (probabilities per scan)."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    range_noise_m: float = Field(0.02, ge=0, description='Gaussian range noise sigma')
    dead_beams_probability: float = Field(0.3, ge=0, le=1)
    max_dead_beams: int = Field(4, ge=0, description='rows emptied when beams die')
    sector_probability: float = Field(0.3, ge=0, le=1, description='an azimuth sector blocked')
    max_sector_deg: float = Field(60.0, ge=0, le=360)
    max_pixel_dropout: float = Field(0.1, ge=0, le=1, description='share of pixels dropped')


class AugmentConfig(BaseModel):
    """Training-time augmentation of pairs."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    yaw_roll: bool = Field(True, description='turn the reference sensor by a random yaw')
    roll_step_columns: int = Field(1, ge=1, description='yaw step in image columns')
    max_roll_deg: float = Field(180.0, gt=0, le=180,
                                description='turn by at most this much either way')
    sensor: SensorAugmentConfig | None = Field(
        default_factory=SensorAugmentConfig, description='sensor effects; None: off')


def add_sensor_effects(image: np.ndarray, config: SensorAugmentConfig,
                       rng: np.random.Generator) -> np.ndarray:
    """
    One scan's (C, H, W) input with sensor effects drawn from ``rng``; range is plane 0.

    Emptied pixels are -1 in every plane, like pixels without a return.
    """
    out = np.array(image, dtype=np.float32)
    height, width = out.shape[-2:]
    valid = out[0] > 0
    if config.range_noise_m > 0:
        noise = rng.normal(0.0, config.range_noise_m, size=valid.shape).astype(np.float32)
        out[0] = np.where(valid, np.maximum(out[0] + noise, 1e-3), out[0])
    empty = np.zeros((height, width), bool)
    if config.max_dead_beams and rng.random() < config.dead_beams_probability:
        rows = rng.choice(height, int(rng.integers(1, config.max_dead_beams + 1)), replace=False)
        empty[rows] = True
    if config.max_sector_deg > 0 and rng.random() < config.sector_probability:
        span = int(round(rng.uniform(0, config.max_sector_deg) / 360.0 * width))
        start = int(rng.integers(width))
        empty[:, (start + np.arange(span)) % width] = True
    if config.max_pixel_dropout > 0:
        empty |= rng.random((height, width)) < rng.uniform(0, config.max_pixel_dropout)
    out[:, empty] = EMPTY
    return out


def is_prepared(path) -> bool:
    """Whether ``path`` is a folder written by ``prepare_sequence``."""
    path = Path(path)
    return all((path / name).is_file() for name in ('inputs.npy', 'pairs.npz', 'meta.json'))


def normal_planes(channels) -> int | None:
    """Index of the first of the three normal planes in a stacked input, None if absent."""
    offset = 0
    for name in channels:
        if name == 'normal':
            return offset
        offset += CHANNEL_WIDTHS[name]
    return None


def turn_sensor(image: np.ndarray, columns: int, normal_offset: int | None) -> np.ndarray:
    """
    Input of the same scan seen by a sensor turned by +360 * columns / W degrees about z.

    image: (C, H, W) float32 stack; normal_offset: its first normal plane (None: no normals).
    Returns a new (C, H, W) float32 array; empty pixels stay -1.
    """
    out = np.roll(np.asarray(image, dtype=np.float32), columns, axis=-1)
    if normal_offset is not None and columns % out.shape[-1]:
        theta = 2.0 * np.pi * columns / out.shape[-1]
        nx, ny = out[normal_offset], out[normal_offset + 1]
        valid = ~((out[normal_offset:normal_offset + 3] == EMPTY).all(axis=0))
        c, s = np.cos(theta), np.sin(theta)
        # R_z(-theta) n: the normal expressed in the turned sensor's frame
        turned_x = np.where(valid, c * nx + s * ny, EMPTY)
        turned_y = np.where(valid, -s * nx + c * ny, EMPTY)
        out[normal_offset], out[normal_offset + 1] = turned_x, turned_y
    return out


def turned_yaw_deg(yaw_deg, columns: int, width: int):
    """Label of a pair whose reference was turned by ``columns`` columns (``turn_sensor``)."""
    return wrap_deg(np.asarray(yaw_deg, dtype=np.float64) + 360.0 * columns / width)


class PairDataset(Dataset):
    """
    Pairs of one or more prepared folders; item = dict of tensors.

    ``left`` / ``right``: (C, H, W) float32 current / reference inputs, ``overlap`` and
    ``yaw_deg``: float32 labels, ``index``: int64 pair index. channels: the model's input
    channels, taken from each folder's stored planes (``inputs.ScanInputs``; default: the
    default model's); semantic_pca: needed for the ``semantic`` channel.
    """

    def __init__(self, folders, channels=None, augment: AugmentConfig | None = None,
                 seed: int = 0, max_pairs: int | None = None,
                 semantic_pca: SemanticPCA | None = None):
        self.folders = [Path(f) for f in folders]
        if not self.folders:
            raise ValueError('a pair data set needs at least one prepared folder')
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self.table = None if semantic_pca is None else semantic_table(semantic_pca)
        sequence, pairs, overlap, yaw, self.stored = [], [], [], [], []
        for number, folder in enumerate(self.folders):
            if not is_prepared(folder):
                raise FileNotFoundError(f'{folder}: not a prepared pair folder '
                                        '(inputs.npy, pairs.npz, meta.json)')
            meta = json.loads((folder / 'meta.json').read_text())
            self.stored.append(tuple(meta['channels']))
            channels = tuple(channels or DEFAULT_CHANNELS)
            if 'semantic' in channels and self.table is None:
                raise ValueError('a model with the semantic channel needs its semantic_pca')
            self._open(number, channels)  # fails early on planes the folder lacks
            data = np.load(folder / 'pairs.npz')
            sequence.append(np.full(len(data['pairs']), number))
            pairs.append(data['pairs'].astype(np.int64))
            overlap.append(data['overlap'].astype(np.float32))
            yaw.append(data['yaw_deg'].astype(np.float32))
        self.channels = channels
        self.poses = [np.load(f / 'poses.npy') if (f / 'poses.npy').is_file() else None
                      for f in self.folders]
        self.sequence = np.concatenate(sequence)
        self.pairs = np.concatenate(pairs)
        self.overlap = np.concatenate(overlap)
        self.yaw_deg = np.concatenate(yaw)
        if max_pairs is not None and len(self.pairs) > max_pairs:
            keep = np.sort(np.random.default_rng(seed).choice(len(self.pairs), max_pairs,
                                                              replace=False))
            self.sequence, self.pairs = self.sequence[keep], self.pairs[keep]
            self.overlap, self.yaw_deg = self.overlap[keep], self.yaw_deg[keep]
        self._normal_offset = normal_planes(channels)
        self._inputs = None

    def __getstate__(self):
        """Pickle without the memory maps (each worker process opens its own)."""
        state = dict(self.__dict__)
        state['_inputs'] = None
        return state

    def _open(self, number: int, channels) -> ScanInputs:
        folder = self.folders[number]
        classes = folder / 'classes.npy'
        return ScanInputs(np.load(folder / 'inputs.npy', mmap_mode='r'), self.stored[number],
                          channels, np.load(classes, mmap_mode='r') if classes.is_file()
                          else None, self.table, where=str(folder))

    def inputs(self, number: int) -> ScanInputs:
        """Return the (S, C, H, W) model inputs of folder ``number`` (memory mapped)."""
        if self._inputs is None:
            self._inputs = [self._open(n, self.channels) for n in range(len(self.folders))]
        return self._inputs[number]

    def set_epoch(self, epoch: int):
        """Draw a new augmentation per pair each epoch (deterministic in seed, epoch, index)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        """Return the number of pairs."""
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict:
        """Pair ``index``: inputs and labels, the reference turned if augmenting."""
        inputs = self.inputs(int(self.sequence[index]))
        current, reference = self.pairs[index]
        left = np.asarray(inputs[current], dtype=np.float32)
        right = np.asarray(inputs[reference], dtype=np.float32)
        yaw = self.yaw_deg[index]
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        if self.augment is not None and self.augment.yaw_roll:
            width = right.shape[-1]
            step = self.augment.roll_step_columns
            most = int(min(self.augment.max_roll_deg * width / 360.0, width / 2) // step)
            columns = int(rng.integers(-most, most + 1)) * step
            right = turn_sensor(right, columns, self._normal_offset)
            yaw = turned_yaw_deg(yaw, columns, width)
        if self.augment is not None and self.augment.sensor is not None:
            left = add_sensor_effects(left, self.augment.sensor, rng)
            right = add_sensor_effects(right, self.augment.sensor, rng)
        number = int(self.sequence[index])
        poses = self.poses[number]
        positions = (np.full((2, 3), np.nan) if poses is None
                     else poses[[current, reference], :3, 3])
        return {'left': torch.from_numpy(left), 'right': torch.from_numpy(right),
                'overlap': torch.tensor(self.overlap[index], dtype=torch.float32),
                'yaw_deg': torch.tensor(yaw, dtype=torch.float32),
                'index': torch.tensor(index, dtype=torch.int64),
                'sequence': torch.tensor(number, dtype=torch.int64),
                'positions': torch.from_numpy(np.asarray(positions, np.float64))}


class PairSampler(DistributedSampler):
    """
    A DistributedSampler that can cap an epoch and start it part-way through (resume).

    With ``num_replicas=1, rank=0`` it is a plain seeded shuffle. Each epoch is the first
    ``samples_per_replica`` indices of this replica's shard of the seeded permutation.
    """

    def __init__(self, dataset, num_replicas: int = 1, rank: int = 0, shuffle: bool = True,
                 seed: int = 0, samples_per_replica: int | None = None):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle,
                         seed=seed, drop_last=True)
        self.samples_per_replica = samples_per_replica
        self.start = 0

    def set_start(self, start: int):
        """Skip the first ``start`` indices of the current epoch (already trained on)."""
        self.start = int(start)

    def _epoch_indices(self):
        return list(super().__iter__())[:self.samples_per_replica]

    def __iter__(self):
        """Yield this replica's indices of the epoch, from ``start`` on."""
        return iter(self._epoch_indices()[self.start:])

    def __len__(self) -> int:
        """Return the number of indices the next iteration yields."""
        full = super().__len__()
        if self.samples_per_replica is not None:
            full = min(full, self.samples_per_replica)
        return max(full - self.start, 0)
