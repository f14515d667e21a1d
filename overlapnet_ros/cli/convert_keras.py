"""``overlapnet convert-keras``: turn the authors' Keras HDF5 weights into our checkpoint."""

from pathlib import Path


def register(subparsers):
    """Add the ``convert-keras`` subcommand."""
    parser = subparsers.add_parser(
        'convert-keras', help="convert the authors' Keras .weight (HDF5) file to a .pt checkpoint",
        description="Read the OverlapNet authors' Keras weights (e.g. model_geo.weight, depth + "
                    'normals) by layer name and write an overlapnet_ros checkpoint. Their '
                    'geometric model expects depth in raw metres and -1 for empty pixels, '
                    'which is what our preprocessing produces.')
    parser.add_argument('weights', type=Path, metavar='MODEL.weight',
                        help='Keras HDF5 file (model.save or save_weights layout)')
    parser.add_argument('--out', type=Path, required=True, help='checkpoint to write (.pt)')
    parser.add_argument('--channels', default=None,
                        help='comma-separated input channels in training order, e.g. '
                             'range,normal (default: inferred from the first kernel: '
                             '1 range; 4 range,normal; 5 +intensity; 8 range,normal,semantic,'
                             'intensity)')
    parser.set_defaults(run=run)


def run(args) -> int:
    """Convert, save and print a one-line summary."""
    channels = None if args.channels is None else tuple(
        name.strip() for name in args.channels.split(',') if name.strip())
    from overlapnet_ros.core.network.checkpoint import save_checkpoint
    from overlapnet_ros.core.network.keras_weights import convert_keras
    model = convert_keras(args.weights, channels)
    save_checkpoint(args.out, model, meta={'source': f'keras:{args.weights.name}'})
    count = sum(p.numel() for p in model.parameters())
    print(f'wrote {args.out}: channels {",".join(model.config.channels)}, '
          f'{count} parameters')
    return 0
