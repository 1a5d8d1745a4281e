"""colcon build + `ros2 run` resolution: the executables a ROS 2 distro user runs."""

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from conftest import PARAMS, ROOT, spin_until
from nav_msgs.msg import OccupancyGrid as OccupancyGridMsg

from mdp_planner.nodes.conversions import msg_to_grid
from mdp_planner.nodes.qos import LATCHED

EXECUTABLES = ['map_node', 'planner_node', 'decision_node', 'controller_node', 'sim_node',
               'stack', 'train', 'render']


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    """Build the package with colcon into a temporary directory; return the install base."""
    colcon = shutil.which('colcon', path=str(Path(sys.executable).parent))
    assert colcon, 'colcon (colcon-common-extensions) must be installed by make test'
    base = tmp_path_factory.mktemp('colcon')
    result = subprocess.run(
        [colcon, '--log-base', str(base / 'log'), 'build', '--base-paths', str(ROOT),
         '--build-base', str(base / 'build'), '--install-base', str(base / 'install')],
        cwd=base, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return base / 'install'


def ros2_run_path(install, package, executable):
    """Resolve an executable exactly as ros2cli's `ros2 run` does."""
    script = f"""
import os, sys
from ament_index_python.packages import get_package_prefix
prefix = get_package_prefix({package!r})
path = os.path.join(prefix, 'lib', {package!r}, {executable!r})
assert os.path.isfile(path) and os.access(path, os.X_OK), path
print(path)
"""
    env = dict(os.environ, AMENT_PREFIX_PATH=str(install / package))
    out = subprocess.run([sys.executable, '-c', script], env=env, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return Path(out.stdout.strip())


def test_colcon_installs_every_executable_and_the_index(colcon_install):
    prefix = colcon_install / 'mdp_planner'
    assert (prefix / 'share/ament_index/resource_index/packages/mdp_planner').is_file()
    assert (prefix / 'share/mdp_planner/package.xml').is_file()
    assert (prefix / 'share/mdp_planner/config/params.yaml').is_file()
    assert (prefix / 'share/mdp_planner/config/maps/tb3_sandbox.pgm').is_file()
    for exe in EXECUTABLES:
        path = ros2_run_path(colcon_install, 'mdp_planner', exe)
        assert path.parent == prefix / 'lib' / 'mdp_planner'


def test_ros2_run_map_node_publishes_the_map(colcon_install, executor):
    import rclpy
    exe = ros2_run_path(colcon_install, 'mdp_planner', 'map_node')
    prefix = colcon_install / 'mdp_planner'
    purelib = Path(sysconfig.get_path('purelib'))
    site = prefix / purelib.relative_to(Path(sysconfig.get_path('data')))
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix),
               PYTHONPATH=os.pathsep.join([str(site), os.environ.get('PYTHONPATH', '')]))
    proc = subprocess.Popen([str(exe), '--ros-args', '--params-file', str(PARAMS)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        node = rclpy.create_node('colcon_listener')
        executor.add_node(node)
        got = []
        node.create_subscription(OccupancyGridMsg, 'map', got.append, LATCHED)
        assert spin_until(executor, lambda: got, timeout=30.0), 'no map from installed map_node'
        assert msg_to_grid(got[0]).data.shape == (384, 384)
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=10)
    # The installed node found its embedded map in the installed share directory.
    assert str(prefix / 'share' / 'mdp_planner' / 'config' / 'maps') in out, out
