"""
Turn the ``--data`` / ``--val`` arguments into prepared pair folders, preparing on demand.

An argument that already is a prepared folder (``inputs.npy``, ``pairs.npz``, ``meta.json``)
is used as it is. ``sim:SEED`` or ``sim:SEED:SCANS`` is a drive of the built-in simulator
(``data.simulator``), ray cast on the fly without writing its scans. Anything else is opened
with ``data.datasets.open_sequence`` (KITTI folder, Ford Campus, rosbag2). Sequences are
prepared once into ``cache_dir/<name>-<key>``, where the key hashes the sequence and every
setting that changes the result, so a changed setting never reuses stale pairs.
"""

import hashlib
import json
from pathlib import Path

from overlapnet_ros.core.images.projection import ProjectionConfig
from overlapnet_ros.training.dataset import is_prepared
from overlapnet_ros.training.pairs import PairSamplingConfig, prepare_sequence


SIM_PREFIX = 'sim:'


def simulator_spec(spec: str):
    """Parse ``sim:SEED[:SCANS]`` into a SimulatorConfig; raise ValueError if malformed."""
    from overlapnet_ros.data.simulator import SimulatorConfig
    parts = spec[len(SIM_PREFIX):].split(':')
    if not 1 <= len(parts) <= 2 or not all(p.isdigit() for p in parts):
        raise ValueError(f'{spec!r}: a simulated sequence is sim:SEED or sim:SEED:SCANS')
    return SimulatorConfig(seed=int(parts[0]),
                           n_scans=int(parts[1]) if len(parts) == 2 else None)


def cache_key(path, channels, sampling: PairSamplingConfig,
              projection: ProjectionConfig) -> str:
    """Ten hex digits that change with the sequence or any preparation setting."""
    if str(path).startswith(SIM_PREFIX):
        source = simulator_spec(str(path)).model_dump(mode='json')
    else:
        source = str(Path(path).resolve())
    text = json.dumps({'path': source, 'channels': list(channels),
                       'sampling': sampling.model_dump(mode='json'),
                       'projection': projection.model_dump(mode='json')}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def prepared_folder(path, cache_dir, channels, sampling: PairSamplingConfig,
                    projection: ProjectionConfig) -> Path:
    """Return the prepared folder of one sequence argument, preparing it if not cached."""
    simulated = str(path).startswith(SIM_PREFIX)
    if not simulated:
        path = Path(path)
        if is_prepared(path):
            return path
        if not path.exists():
            raise FileNotFoundError(f'training sequence not found: {path}')
    key = cache_key(path, channels, sampling, projection)
    name = str(path).replace(':', '-') if simulated else path.resolve().name
    out = Path(cache_dir) / f'{name}-{key}'
    if is_prepared(out):  # meta.json is written last, so a finished folder has it
        return out
    if simulated:
        from overlapnet_ros.data.simulator import SimulatedSequence
        sequence = SimulatedSequence(simulator_spec(str(path)))
    else:
        from overlapnet_ros.data.datasets import open_sequence
        sequence = open_sequence(path)
    return prepare_sequence(sequence, out, channels=tuple(channels), sampling=sampling,
                            projection=projection)


def prepare_all(paths, cache_dir, channels, sampling: PairSamplingConfig,
                projection: ProjectionConfig) -> list:
    """Return the prepared folders of several sequence arguments, in order."""
    return [prepared_folder(p, cache_dir, channels, sampling, projection) for p in paths]
