"""
The training configuration: one pydantic model, sections data / model / optim / runtime.

Loaded from YAML with ``yaml.safe_load`` and validated (unknown keys are errors); the config
a run actually used is written to ``RUN_DIR/config.yaml``. Defaults are the paper's where
it gives a value (lr decayed by 0.99 per epoch, at most 100 epochs, eq. 8 constants) and the
authors' code where it does not (loss weights 5 : 1), except the learning rate: the paper's
1e-3 was used with the authors' Adagrad (and a 0.1x first epoch); with Adam at 1e-3 or 3e-4
the leg's features here blew up (mean 0.1 -> 36 within 75 steps, delta head saturated) or
died (mean -> 0.005, constant overlap) within 100 steps of batch 8 on simulator pairs, while
1e-4 trained stably (validation AUC 0.87 -> 0.91, overlap loss 0.45 -> 0.26).
"""

from pathlib import Path
from typing import Literal

from overlapnet_ros.core.network.model import ModelConfig
from overlapnet_ros.training.dataset import AugmentConfig
from overlapnet_ros.training.losses import LossConfig
from overlapnet_ros.training.pairs import PairSamplingConfig
from overlapnet_ros.training.retrieval import RetrievalConfig
import pydantic
from pydantic import BaseModel, ConfigDict, Field
import yaml


class DataConfig(BaseModel):
    """Which sequences train and validate, and how their pairs are drawn."""

    model_config = ConfigDict(extra='forbid')

    train: list[str] = Field(default_factory=list,
                             description='training sequences: KITTI folders, bags or prepared')
    val: list[str] = Field(default_factory=list,
                           description='validation sequences (never the training ones)')
    cache_dir: str | None = Field(None, description='prepared pairs; None: RUN_DIR/cache')
    sampling: PairSamplingConfig = Field(default_factory=PairSamplingConfig)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    val_max_pairs: int | None = Field(2000, ge=1, description='validation pairs used')
    retrieval: RetrievalConfig | None = Field(
        default_factory=RetrievalConfig,
        description='retrieval protocol on each validation drive; None: pairs only')
    workers: int = Field(0, ge=0, description='DataLoader worker processes')
    prepare_workers: int = Field(2, ge=1, description='processes for ground truth')


class OptimConfig(BaseModel):
    """Optimiser, schedule and loss."""

    model_config = ConfigDict(extra='forbid')

    lr: float = Field(1e-4, gt=0, description='Adam learning rate (paper: 1e-3, see above)')
    lr_decay: float = Field(0.99, gt=0, le=1, description='lr factor per epoch')
    warmup_steps: int = Field(0, ge=0, description='linear lr ramp over the first steps')
    epochs: int = Field(100, ge=1)
    steps_per_epoch: int | None = Field(None, ge=1,
                                        description='cap on optimiser steps per epoch')
    batch_size: int = Field(8, ge=1, description='pairs per step and process')
    grad_clip: float | None = Field(None, gt=0, description='max gradient norm')
    frozen: list[str] = Field(
        default_factory=list, description='parameter name prefixes kept fixed, e.g. [leg, '
        'circular_heads] to train a descriptor head alone on trained legs')
    loss: LossConfig = Field(default_factory=LossConfig)


class RuntimeConfig(BaseModel):
    """Where and how long the loop runs, and what it writes."""

    model_config = ConfigDict(extra='forbid')

    device: Literal['auto', 'cpu', 'cuda'] = 'auto'
    bf16: bool = Field(True, description='bfloat16 autocast of leg and delta head')
    blocked_delta_head: bool = Field(True, description='DeltaHead.forward_blocked in training')
    threads: int | None = Field(None, ge=1, description='torch CPU threads per process')
    seed: int = 0
    checkpoint_every_steps: int = Field(200, ge=1)
    max_steps: int | None = Field(None, ge=1, description='stop after this many steps')
    max_minutes: float | None = Field(None, gt=0, description='wall-clock training budget')
    best_metric: Literal['auc', 'f1_max', 'overlap_mae', 'yaw_error_mean_deg',
                         'retrieval_auc', 'retrieval_recall_at_1',
                         'retrieval_two_stage_auc',
                         'retrieval_detector_recall_at_1'] = 'retrieval_auc'
    loop_threshold: float = Field(0.3, ge=0, le=1, description='overlap of a true loop')


class TrainConfig(BaseModel):
    """Everything one training run depends on."""

    model_config = ConfigDict(extra='forbid')

    data: DataConfig = Field(default_factory=DataConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    runtime: RuntimeConfig = Field(default_factory=RuntimeConfig)
    init_weights: str | None = Field(None, description='start from this checkpoint')


def load_config(path=None, overrides: dict | None = None) -> TrainConfig:
    """
    Read a YAML training config (None: defaults), apply dotted overrides, validate.

    overrides: {'runtime.max_steps': 10, ...}; a None value leaves the key as it is.
    Raises ValueError naming the file and the first invalid key.
    """
    raw = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f'training config not found: {path}')
        raw = yaml.safe_load(path.read_text()) or {}
        if not isinstance(raw, dict):
            raise ValueError(f'{path}: a training config is a YAML mapping')
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        section = raw
        *parents, leaf = key.split('.')
        for name in parents:
            section = section.setdefault(name, {})
        section[leaf] = value
    try:
        return TrainConfig.model_validate(raw)
    except pydantic.ValidationError as error:
        first = error.errors()[0]
        where = '.'.join(str(part) for part in first['loc'])
        raise ValueError(f'{path or "training config"}: {where}: {first["msg"]}') from None


def write_config(config: TrainConfig, path) -> Path:
    """Write the config as YAML (the file ``load_config`` reads back to the same config)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(config.model_dump(mode='json'), sort_keys=False))
    return path
