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
from overlapnet_ros.data.simulator import parse_simulator_spec, SIM_PREFIX
from overlapnet_ros.training.dataset import is_prepared
from overlapnet_ros.training.pairs import PairSamplingConfig, prepare_sequence


def cache_key(path, channels, sampling: PairSamplingConfig,
              projection: ProjectionConfig) -> str:
    """Ten hex digits that change with the sequence or any preparation setting."""
    if str(path).startswith(SIM_PREFIX):
        source = parse_simulator_spec(str(path)).model_dump(mode='json')
    else:
        source = str(Path(path).resolve())
    text = json.dumps({'path': source, 'channels': list(channels),
                       'sampling': sampling.model_dump(mode='json'),
                       'projection': projection.model_dump(mode='json')}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def _open(path, simulated: bool):
    if simulated:
        from overlapnet_ros.data.simulator import SimulatedSequence
        return SimulatedSequence(parse_simulator_spec(str(path)))
    from overlapnet_ros.data.datasets import open_sequence
    return open_sequence(path)


def prepared_folder(path, cache_dir, channels, sampling: PairSamplingConfig,
                    projection: ProjectionConfig, retrieval=None, workers: int = 1) -> Path:
    """
    Return the prepared folder of one sequence argument, preparing it if not cached.

    retrieval: a ``retrieval.RetrievalConfig`` to also write the folder's retrieval ground
    truth (validation drives); a folder prepared elsewhere, without its sequence, gets none.
    """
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
    sequence = None
    if not is_prepared(out):  # meta.json is written last, so a finished folder has it
        sequence = _open(path, simulated)
        prepare_sequence(sequence, out, channels=tuple(channels), sampling=sampling,
                         projection=projection, workers=workers)
    if retrieval is not None and not (out / 'retrieval.npz').is_file():
        from overlapnet_ros.training.retrieval import prepare_retrieval
        prepare_retrieval(sequence or _open(path, simulated), out, retrieval, workers=workers)
    return out


def prepare_all(paths, cache_dir, channels, sampling: PairSamplingConfig,
                projection: ProjectionConfig, retrieval=None, workers: int = 1) -> list:
    """Return the prepared folders of several sequence arguments, in order."""
    return [prepared_folder(p, cache_dir, channels, sampling, projection, retrieval, workers)
            for p in paths]
