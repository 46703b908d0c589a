"""colcon builds the package in a temporary workspace, and the installed node starts.

What a Jazzy user does (``colcon build`` then ``ros2 run``), with the venv's colcon and the
venv as the underlay (AMENT_PREFIX_PATH). The package is copied first so that colcon's
build/ and install/ never land in the working tree.
"""

import os
import shutil
import subprocess
import sys
import time

from hybrid_allocator_ros.process import NodeProcess
from hybrid_allocator_ros.process import ros_environment
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = 'hybrid_allocator_ros'
COPY_IGNORE = shutil.ignore_patterns(
    '.venv', '.git', 'build', 'install', 'log', 'out', '*.egg-info', '__pycache__',
    '.pytest_cache', '*.db3', '*.mcap')


def colcon():
    """Return the colcon executable beside this Python, or skip."""
    path = os.path.join(os.path.dirname(sys.executable), 'colcon')
    if not os.path.exists(path):
        path = shutil.which('colcon')
    if not path:
        pytest.skip('colcon is not installed (pip install colcon-common-extensions)')
    return path


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    """Build a copy of the package with colcon; return the workspace path."""
    ws = tmp_path_factory.mktemp('colcon_ws')
    shutil.copytree(ROOT, ws / 'src' / PACKAGE, ignore=COPY_IGNORE)
    env = ros_environment()
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    result = subprocess.run(
        [colcon(), '--log-base', str(ws / 'log'), 'build',
         '--base-paths', str(ws / 'src'),
         '--build-base', str(ws / 'build'), '--install-base', str(ws / 'install')],
        cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return ws


def test_install_tree(workspace):
    """The executable, the ament index marker, package.xml and the default config."""
    prefix = workspace / 'install' / PACKAGE  # colcon's default isolated layout
    for rel in ['lib/hybrid_allocator_ros/hybrid_allocator',
                'share/ament_index/resource_index/packages/hybrid_allocator_ros',
                'share/hybrid_allocator_ros/package.xml',
                'share/hybrid_allocator_ros/config/hybrid_allocator.yaml',
                'share/hybrid_allocator_ros/config/vehicles/bluerov2_heavy.yaml',
                'share/hybrid_allocator_ros/launch/hybrid_allocator.launch.py',
                'share/hybrid_allocator_ros/msg_conventions.md']:
        assert (prefix / rel).is_file(), rel
    assert os.access(prefix / 'lib/hybrid_allocator_ros/hybrid_allocator', os.X_OK)


def test_installed_node_starts_and_stops(workspace, tmp_path, private_domain):
    """What ros2 run runs: the installed script, the installed config; clean exit on SIGINT."""
    prefix = workspace / 'install' / PACKAGE
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    # A domain of its own within the 0..101 Fast DDS maps to ports (ROS_DOMAIN_ID + 100 was not).
    env = ros_environment(domain_id=private_domain)
    # What sourcing install/setup.bash does for this package.
    env['PYTHONPATH'] = os.pathsep.join([str(site), env.get('PYTHONPATH', '')])
    env['AMENT_PREFIX_PATH'] = os.pathsep.join([str(prefix), env['AMENT_PREFIX_PATH']])
    log = tmp_path / 'node.log'
    proc = NodeProcess(
        str(prefix / 'lib' / PACKAGE / 'hybrid_allocator'),
        ros_args=['--params-file',
                  str(prefix / 'share' / PACKAGE / 'config' / 'hybrid_allocator.yaml')],
        env=env, log_path=log)
    with proc:
        deadline = time.monotonic() + 20.0
        while proc.running() and time.monotonic() < deadline and 'ready' not in log.read_text():
            time.sleep(0.05)
        assert proc.running(), log.read_text()
        assert 'ready' in log.read_text()
        code = proc.stop()
    assert code == 0, log.read_text()
    # ... and with that environment the package comes from the install tree, not the venv.
    code = 'import hybrid_allocator_ros; print(hybrid_allocator_ros.__file__)'
    where = subprocess.run(
        [sys.executable, '-c', code],
        env=env, cwd=tmp_path, capture_output=True, text=True).stdout
    assert where.startswith(str(site)), where
