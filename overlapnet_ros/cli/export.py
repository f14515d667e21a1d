"""``overlapnet export``: a training checkpoint as a small inference checkpoint (fp16)."""

import json
from pathlib import Path


def run(args) -> int:
    """Load, re-save with float16 weights, check the round trip, print a summary."""
    import torch
    from overlapnet_ros.core.network.checkpoint import (load_checkpoint, read_checkpoint,
                                                        save_checkpoint)
    meta = dict(read_checkpoint(args.checkpoint).get('meta') or {})
    model = load_checkpoint(args.checkpoint)
    meta['source'] = str(args.checkpoint.name)
    save_checkpoint(args.out, model, meta, half=not args.fp32)
    reloaded = load_checkpoint(args.out)
    worst = max(float((a - b).abs().max()) for a, b in
                zip(model.state_dict().values(), reloaded.state_dict().values()))
    print(json.dumps({'out': str(args.out), 'bytes': args.out.stat().st_size,
                      'dtype': 'float32' if args.fp32 else 'float16',
                      'max_weight_change': worst, 'step': meta.get('step'),
                      'torch': torch.__version__}))
    return 0


def register(subparsers):
    """Add the ``export`` verb."""
    parser = subparsers.add_parser(
        'export', help='write a checkpoint with float16 weights for shipping / inference',
        description='Read an OverlapNet checkpoint (e.g. RUN_DIR/best.pt from overlapnet '
                    'train) and write it with float16 weights (half the size; loading casts '
                    'back to float32). Its provenance (step, validation metrics) is kept.')
    parser.add_argument('checkpoint', type=Path, help='checkpoint to read (.pt)')
    parser.add_argument('--out', type=Path, required=True, help='checkpoint to write (.pt)')
    parser.add_argument('--fp32', action='store_true', help='keep float32 weights')
    parser.set_defaults(run=run)
