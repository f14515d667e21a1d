"""
The training loop: data, model, Adam, epochs, validation, checkpoints, resume, time budget.

A run folder holds ``config.yaml`` (the config used), ``last.pt`` / ``best.pt`` (checkpoints
``{state_dict, config, version, meta}`` from ``core.network.checkpoint.save_checkpoint``),
``train_state.pt`` (optimiser, schedule and position, for ``resume``), ``metrics.jsonl`` (one
JSON record per validation) and ``cache/`` (prepared pairs unless ``data.cache_dir`` is set).
Under torchrun every process trains on its shard of the pairs and only rank 0 writes.
"""

from dataclasses import dataclass
import json
import math
from pathlib import Path
import time

import numpy as np
from overlapnet_ros.core.images.projection import ProjectionConfig
from overlapnet_ros.core.network.checkpoint import read_checkpoint, save_checkpoint
from overlapnet_ros.core.network.inference import native_bf16
from overlapnet_ros.core.network.model import ModelConfig, OverlapNet
from overlapnet_ros.data.simulator import parse_simulator_spec as simulator_spec, SIM_PREFIX
from overlapnet_ros.training import distributed
from overlapnet_ros.training.cache import prepare_all
from overlapnet_ros.training.config import TrainConfig, write_config
from overlapnet_ros.training.dataset import PairDataset, PairSampler
from overlapnet_ros.training.inputs import fit_semantic_pca, STORED_CHANNELS, widen_input
from overlapnet_ros.training.retrieval import retrieval_metrics
from overlapnet_ros.training.step import PairForward, train_step
from overlapnet_ros.training.validation import score, validate
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm import tqdm

HIGHER_IS_BETTER = {'auc': True, 'f1_max': True, 'overlap_mae': False,
                    'yaw_error_mean_deg': False, 'retrieval_auc': True,
                    'retrieval_recall_at_1': True, 'retrieval_two_stage_auc': True,
                    'retrieval_detector_recall_at_1': True}


@dataclass
class TrainResult:
    """What a finished (or stopped) run leaves: the model and where it stands."""

    model: OverlapNet
    step: int
    epoch: int
    stopped_by: str
    last_metrics: dict | None


def learning_rate(optim, epoch: int, step: int) -> float:
    """lr0 * decay^epoch (paper), ramped up linearly over the first ``warmup_steps`` steps."""
    ramp = min(1.0, (step + 1) / optim.warmup_steps) if optim.warmup_steps else 1.0
    return optim.lr * optim.lr_decay ** epoch * ramp


def set_learning_rate(optimizer, optim, epoch: int, step: int):
    """Set every parameter group's lr for the coming step (``learning_rate``)."""
    for group in optimizer.param_groups:
        group['lr'] = learning_rate(optim, epoch, step)


def _better(metric: str, value, best) -> bool:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return best is None
    if best is None:
        return True
    return value > best if HIGHER_IS_BETTER[metric] else value < best


def _sequence_id(spec: str) -> str:
    if spec.startswith(SIM_PREFIX):  # one simulated town per environment and seed
        config = simulator_spec(spec)
        return f'simulator seed {config.seed}, town {config.town}'
    return str(Path(spec).resolve())


def _json_safe(record: dict) -> dict:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in record.items()}


class Trainer:
    """One training run in ``run_dir`` (see the module docstring); ``run()`` trains."""

    def __init__(self, config: TrainConfig, run_dir, resume: bool = False):
        self.config = config
        self.run_dir = Path(run_dir)
        self.resume = resume
        self.ctx = distributed.setup(config.runtime.device)
        runtime = config.runtime
        threads = runtime.threads
        if threads is None and self.ctx.device.type == 'cpu' and self.ctx.distributed:
            threads = max(1, torch.get_num_threads() // self.ctx.world_size)
        if threads is not None:
            torch.set_num_threads(threads)
        # bfloat16 on a CPU without it natively is emulated, several times slower.
        self.bf16 = runtime.bf16 and (self.ctx.device.type != 'cpu' or native_bf16())
        self.started = time.monotonic()

    def _data(self):
        cfg = self.config
        if not cfg.data.train:
            raise ValueError('no training sequences (data.train / --data)')
        overlap = set(map(_sequence_id, cfg.data.train)) & set(map(_sequence_id, cfg.data.val))
        if overlap:
            raise ValueError(f'validation sequences must differ from training ones: {overlap}')
        cache = Path(cfg.data.cache_dir) if cfg.data.cache_dir else self.run_dir / 'cache'
        projection = ProjectionConfig(height=cfg.model.height, width=cfg.model.width)
        args = (cache, STORED_CHANNELS, cfg.data.sampling, projection)
        workers = {'workers': cfg.data.prepare_workers}
        if self.ctx.is_main:  # rank 0 prepares, the others then find the finished cache
            prepare_all(cfg.data.train, *args, **workers)
            prepare_all(cfg.data.val, *args, cfg.data.retrieval, **workers)
        distributed.barrier(self.ctx)
        folders = prepare_all(cfg.data.train, *args)
        if 'semantic' in cfg.model.channels and cfg.model.semantic_pca is None:
            # fitted once on the training data, then part of the model (and its checkpoint)
            pca = fit_semantic_pca(folders, seed=cfg.runtime.seed)
            self.config = cfg = cfg.model_copy(update={
                'model': cfg.model.model_copy(update={'semantic_pca': pca})})
            if self.ctx.is_main:
                write_config(cfg, self.run_dir / 'config.yaml')
        pca = cfg.model.semantic_pca
        train = PairDataset(folders, cfg.model.channels, cfg.data.augment,
                            seed=cfg.runtime.seed, semantic_pca=pca)
        val = None
        if cfg.data.val:
            val = PairDataset(prepare_all(cfg.data.val, *args, cfg.data.retrieval),
                              cfg.model.channels, seed=cfg.runtime.seed,
                              max_pairs=cfg.data.val_max_pairs, semantic_pca=pca)
        return train, val

    def _model(self) -> OverlapNet:
        torch.manual_seed(self.config.runtime.seed)  # same initial weights on every rank
        model = OverlapNet(self.config.model)
        source = self.run_dir / 'last.pt' if self.resume else self.config.init_weights
        if source is not None:
            payload = read_checkpoint(source)
            stored = ModelConfig.model_validate(payload['config'])
            wanted = self.config.model
            # A network may start a descriptor head (initialised) or take more input
            # channels (their first-layer weights start at zero: the same function at first).
            grown = {'descriptor_dim': wanted.descriptor_dim, 'channels': wanted.channels,
                     'semantic_pca': wanted.semantic_pca}
            added = (not self.resume and stored.descriptor_dim in (0, wanted.descriptor_dim)
                     and set(stored.channels) <= set(wanted.channels)
                     and stored.model_copy(update=grown) == wanted)
            if stored != wanted and not added:
                raise ValueError(f'{source}: its model config {payload["config"]} differs '
                                 f'from the training config {wanted.model_dump()}')
            weights = widen_input(payload['state_dict'], stored.channels, wanted.channels)
            missing, _ = model.load_state_dict(weights, strict=not added)
            if added and any(not key.startswith('descriptor_head.') for key in missing):
                raise ValueError(f'{source}: weights miss {missing}')
        for name, parameter in model.named_parameters():
            if any(name.startswith(prefix) for prefix in self.config.optim.frozen):
                parameter.requires_grad_(False)
        return model.to(self.ctx.device)

    def _save(self, model, optimizer, state: dict, metrics=None, best=False):
        if not self.ctx.is_main:
            return
        meta = {'step': state['step'], 'epoch': state['epoch'],
                'metrics': _json_safe(metrics) if metrics else None}
        save_checkpoint(self.run_dir / 'last.pt', model, meta)
        if best:
            save_checkpoint(self.run_dir / 'best.pt', model, meta)
        torch.save({'optimizer': optimizer.state_dict(), **state},
                   self.run_dir / 'train_state.pt')

    def _validate(self, model, val, state, losses, epoch_done):
        cfg = self.config.runtime
        record = {'step': state['step'], 'epoch': state['epoch'], 'epoch_done': epoch_done,
                  'skipped_steps': state['skipped_steps'],
                  'elapsed_s': round(time.monotonic() - self.started, 1)}
        sums = distributed.mean_over_ranks(self.ctx, [sum(x) for x in zip(*losses)]
                                           if losses else [0.0] * 5)
        if losses:
            names = ('train_loss', 'train_overlap_loss', 'train_yaw_loss',
                     'train_descriptor_loss', 'seconds_per_step')
            record.update({name: total / len(losses) for name, total in zip(names, sums)})
        if val is not None:
            started = time.monotonic()
            shard = validate(model, val, self.ctx.device, self.bf16,
                             (self.ctx.rank, self.ctx.world_size))
            record.update(score(val, distributed.gather_objects(self.ctx, shard),
                                cfg.loop_threshold))
            if self.ctx.is_main:
                record.update(self._retrieval(model, val))
            record['val_seconds'] = round(time.monotonic() - started, 1)
        return record

    def _retrieval(self, model, val) -> dict:
        """Average the retrieval metrics over the validation drives that have retrieval.npz."""
        runs = []
        for number, folder in enumerate(val.folders):
            if (folder / 'retrieval.npz').is_file():
                truth = dict(np.load(folder / 'retrieval.npz'))
                runs.append(retrieval_metrics(model, val.inputs(number), val.poses[number],
                                              truth))
        if not runs:
            return {}
        return {key: (float(np.mean([r[key] for r in runs if r[key] is not None]))
                      if any(r[key] is not None for r in runs) else None) for key in runs[0]}

    def run(self) -> TrainResult:
        """Train until the epochs, ``max_steps`` or ``max_minutes`` run out; save; return."""
        cfg, ctx, runtime = self.config, self.ctx, self.config.runtime
        if ctx.is_main:
            write_config(cfg, self.run_dir / 'config.yaml')
        train_set, val_set = self._data()
        model = self._model()
        forward = PairForward(model, self.bf16, runtime.blocked_delta_head)
        if ctx.distributed:
            forward = DistributedDataParallel(
                forward, device_ids=[ctx.device] if ctx.device.type == 'cuda' else None)
        optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad],
                                     lr=cfg.optim.lr)
        state = {'step': 0, 'epoch': 0, 'step_in_epoch': 0, 'best': None, 'skipped_steps': 0}
        if self.resume:
            saved = torch.load(self.run_dir / 'train_state.pt', map_location='cpu',
                               weights_only=True)
            optimizer.load_state_dict(saved.pop('optimizer'))
            state.update(saved)
        batch = cfg.optim.batch_size
        cap = cfg.optim.steps_per_epoch * batch if cfg.optim.steps_per_epoch else None
        sampler = PairSampler(train_set, ctx.world_size, ctx.rank, seed=runtime.seed,
                              samples_per_replica=cap)
        if len(sampler) < batch:
            raise ValueError(f'{len(train_set)} training pairs give no full batch of {batch} '
                             f'per process ({ctx.world_size} processes)')
        loader = DataLoader(train_set, batch_size=batch, sampler=sampler, drop_last=True,
                            num_workers=cfg.data.workers)
        stopped_by, record, losses, val_seconds = 'epochs', None, [], 0.0
        while state['epoch'] < cfg.optim.epochs:
            if runtime.max_steps is not None and state['step'] >= runtime.max_steps:
                stopped_by = 'max_steps'
                break
            sampler.set_epoch(state['epoch'])
            train_set.set_epoch(state['epoch'])
            sampler.set_start(0)
            total = len(sampler) // batch
            sampler.set_start(state['step_in_epoch'] * batch)
            bar = tqdm(total=total, initial=state['step_in_epoch'], disable=not ctx.is_main,
                       desc=f'epoch {state["epoch"] + 1}/{cfg.optim.epochs}', unit='step')
            stop = None
            for item in loader:
                set_learning_rate(optimizer, cfg.optim, state['epoch'], state['step'])
                started = time.monotonic()
                loss, parts = train_step(forward, optimizer, item, cfg.optim.loss, ctx.device,
                                         cfg.optim.grad_clip)
                if not parts['skipped']:
                    losses.append((loss, parts['overlap'], parts['yaw'],
                                   parts.get('descriptor', 0.0), time.monotonic() - started))
                else:
                    state['skipped_steps'] += 1
                    if ctx.is_main:
                        tqdm.write(f'step {state["step"] + 1}: loss {loss:.4g}, non-finite loss '
                                   f'or gradient, batch skipped '
                                   f'({state["skipped_steps"]} so far)')
                state['step'] += 1
                state['step_in_epoch'] += 1
                bar.update()
                bar.set_postfix(loss=f'{loss:.3f}', overlap=f'{parts["overlap"]:.3f}',
                                yaw=f'{parts["yaw"]:.3f}')
                stop = self._stop_reason(state['step'], val_seconds)
                if distributed.any_true(ctx, stop is not None):
                    stop = stop or 'another rank'
                    break
                if state['step'] % runtime.checkpoint_every_steps == 0:
                    self._save(model, optimizer, state)
            bar.close()
            epoch_done = state['step_in_epoch'] >= total
            if epoch_done:
                state['epoch'] += 1
                state['step_in_epoch'] = 0
            if epoch_done or losses:
                record = self._validate(model, val_set, state, losses, epoch_done)
                record['lr'] = optimizer.param_groups[0]['lr']
                val_seconds = record.get('val_seconds', 0.0)
                losses = []
                value = record.get(runtime.best_metric)
                best = _better(runtime.best_metric, value, state['best'])
                if best and value is not None and math.isfinite(value):
                    state['best'] = value
                self._save(model, optimizer, state, record, best=best)
                if ctx.is_main:
                    with open(self.run_dir / 'metrics.jsonl', 'a') as log:
                        log.write(json.dumps(_json_safe(record)) + '\n')
                    tqdm.write(json.dumps(_json_safe(record)))
            if stop is not None:
                stopped_by = stop
                break
        distributed.barrier(ctx)
        distributed.teardown(ctx)
        return TrainResult(model, state['step'], state['epoch'], stopped_by, record)

    def _stop_reason(self, step: int, val_seconds: float):
        runtime = self.config.runtime
        if runtime.max_steps is not None and step >= runtime.max_steps:
            return 'max_steps'
        if runtime.max_minutes is not None:
            # leave room for the final validation, as long as the last one took
            if time.monotonic() - self.started + val_seconds >= 60 * runtime.max_minutes:
                return 'max_minutes'
        return None


def train(config: TrainConfig, run_dir, resume: bool = False) -> TrainResult:
    """Train OverlapNet with ``config`` into ``run_dir`` (see ``Trainer``)."""
    return Trainer(config, run_dir, resume).run()
