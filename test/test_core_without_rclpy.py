"""The ROS-free layers import and run with rclpy unavailable."""

from pathlib import Path
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[1] / 'overlapnet_ros'
SCRIPT = """
import sys, pkgutil, importlib
sys.modules['rclpy'] = None  # any 'import rclpy' now raises ImportError
import overlapnet_ros.core, overlapnet_ros.data
names = []
for package in (overlapnet_ros.core, overlapnet_ros.data):
    for info in pkgutil.walk_packages(package.__path__, package.__name__ + '.'):
        importlib.import_module(info.name)
        names.append(info.name)
from overlapnet_ros.core.images.projection import project
import numpy as np
assert project(np.ones((5, 4), np.float32)).range_m.shape == (64, 900)
loaded = [m for m in sys.modules if m.startswith('rclpy') and sys.modules[m] is not None]
assert not loaded, loaded
print('\\n'.join(names))
"""


def test_core_and_data_import_without_rclpy():
    result = subprocess.run([sys.executable, '-c', SCRIPT], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    imported = set(result.stdout.split())
    on_disk = set()
    for layer in ('core', 'data'):
        for path in (ROOT / layer).rglob('*.py'):
            parts = path.relative_to(ROOT.parent).with_suffix('').parts
            if parts[-1] == '__init__':
                parts = parts[:-1]
            if len(parts) > 2:  # the layer package itself is imported by the script
                on_disk.add('.'.join(parts))
    # every module of both layers was imported, none skipped
    assert imported == on_disk
