"""
Predict overlap and yaw of validation pairs and score them (``metrics.validation_metrics``).

Each scan is run through the leg once; the heads then match each current scan against all
its reference scans in one call. On CPU this uses ``core.network.inference.FastOverlapNet`` (the
same function as the model, several times faster); on CUDA the model's own blocked heads.
"""

import numpy as np
from overlapnet_ros.core.network.inference import FastOverlapNet
from overlapnet_ros.training.metrics import validation_metrics
import torch

EMBED_BATCH = 16


def _embed(model, inputs, scans, device, bf16, fast):
    features = {}
    for start in range(0, len(scans), EMBED_BATCH):
        chunk = scans[start:start + EMBED_BATCH]
        images = np.asarray(inputs[np.sort(chunk)], dtype=np.float32)
        if fast is not None:
            out = fast.embed(images)
        else:
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                out = model.embed(torch.from_numpy(images).to(device)).float()
        features.update(zip(np.sort(chunk).tolist(), out))
    return features


@torch.no_grad()
def predict_pairs(model, dataset, indices, device: torch.device, bf16: bool = True):
    """
    Overlap (K,) and yaw_deg (K,) float64 predictions for pairs ``indices`` of a PairDataset.

    The model is left in the train / eval mode it had.
    """
    was_training = model.training
    model.eval()
    indices = np.asarray(indices, dtype=np.int64)
    overlap = np.zeros(len(indices))
    yaw = np.zeros(len(indices))
    fast = FastOverlapNet(model, bf16=bf16) if device.type == 'cpu' else None
    for number in np.unique(dataset.sequence[indices]):
        mine = np.flatnonzero(dataset.sequence[indices] == number)
        pairs = dataset.pairs[indices[mine]]
        features = _embed(model, dataset.inputs(int(number)), np.unique(pairs), device, bf16,
                          fast)
        for current in np.unique(pairs[:, 0]):
            rows = mine[pairs[:, 0] == current]
            refs = torch.stack([features[r] for r in dataset.pairs[indices[rows], 1].tolist()])
            query = features[int(current)]
            if fast is not None:
                overlap[rows], yaw[rows] = fast.overlap_and_yaw(query, refs)
            else:
                with torch.autocast(device.type, dtype=torch.bfloat16,
                                    enabled=bf16 and model.is_paper):
                    o, logits = model.heads(query[None], refs, blocked=True)
                overlap[rows] = o.float().cpu().numpy()
                yaw[rows] = model.yaw_deg(logits)
    model.train(was_training)
    return overlap, yaw


def validate(model, dataset, device: torch.device, bf16: bool = True, shard=(0, 1)) -> dict:
    """
    Predict this process's shard of the validation pairs.

    shard: (rank, world_size); this process takes pairs rank, rank + world_size, ...
    Returns {'indices', 'overlap', 'yaw_deg'} for gathering and scoring with ``score``.
    """
    indices = np.arange(shard[0], len(dataset), shard[1])
    overlap, yaw = predict_pairs(model, dataset, indices, device, bf16)
    return {'indices': indices, 'overlap': overlap, 'yaw_deg': yaw}


def score(dataset, shards: list, loop_threshold: float = 0.3) -> dict:
    """Compute the validation metrics of gathered shard predictions (``validate`` outputs)."""
    indices = np.concatenate([s['indices'] for s in shards])
    overlap = np.concatenate([s['overlap'] for s in shards])
    yaw = np.concatenate([s['yaw_deg'] for s in shards])
    return validation_metrics(overlap, yaw, dataset.overlap[indices], dataset.yaw_deg[indices],
                              loop_threshold)
