"""Shared pytest fixtures: an isolated ROS domain, one rclpy context per session, spinning.

Node tests take the ``ros`` fixture (rclpy initialised once for the session) and spin
with :func:`spin_until`, never an unbounded spin. The domain id is picked per test
session so that two test runs on one machine never hear each other.
"""

import os
import signal
import time
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Everything a test reads lives in the repository: a clone on its own tests itself.
MAPS = ROOT / 'config' / 'maps'
MOVINGAI = ROOT / 'test' / 'data' / 'movingai'
DEFAULT_MAP = ROOT / 'config' / 'maps' / 'tb3_sandbox.yaml'
PARAMS = ROOT / 'config' / 'params.yaml'
REAL_MAPS = ['tb3_sandbox', 'depot', 'depot_keepout', 'warehouse']

# Before anything imports rclpy: a domain of our own, discovery on this host only.
os.environ.setdefault('ROS_DOMAIN_ID', str(1 + os.getpid() % 100))
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')


@pytest.fixture(scope='session', autouse=True)
def roadmap_cache_home(tmp_path_factory):
    """Point XDG_CACHE_HOME at a session temporary folder for every test.

    map_node caches roadmaps under ``$XDG_CACHE_HOME/mdp_planner/roadmaps``; a test run
    must neither fill the user's ~/.cache nor reuse a roadmap an older build left there.
    Set in os.environ so that nodes started as subprocesses inherit it.
    """
    home = tmp_path_factory.mktemp('xdg_cache')
    old = os.environ.get('XDG_CACHE_HOME')
    os.environ['XDG_CACHE_HOME'] = str(home)
    yield home
    if old is None:
        os.environ.pop('XDG_CACHE_HOME', None)
    else:
        os.environ['XDG_CACHE_HOME'] = old


def process_state(pid) -> str:
    """The state letter of process ``pid`` (proc(5): R, S, Z for dead but unreaped ...).

    Raises OSError when there is no such process (or it is not ours to read).
    """
    return (Path('/proc') / str(pid) / 'stat').read_text().rsplit(')', 1)[1].split()[0]


def our_processes():
    """Process ids of live mdp_planner processes on this session's ROS domain, not ours."""
    domain = f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']}".encode()
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if process_state(entry.name) == 'Z':
                continue    # dead, not yet reaped
            cmdline = (entry / 'cmdline').read_bytes()
            environ = (entry / 'environ').read_bytes().split(b'\0')
        except OSError:
            continue        # gone meanwhile, or not ours to read
        if b'mdp_planner' in cmdline and domain in environ:
            found.append(int(entry.name))
    return found


@pytest.fixture(scope='module', autouse=True)
def no_process_left_behind():
    """After each module: no node process of ours may outlive its test (kill and warn).

    A leftover sim_node would go on publishing clock and odometry into the next test.
    """
    yield
    deadline = time.monotonic() + 10.0
    while our_processes() and time.monotonic() < deadline:
        time.sleep(0.2)
    left = our_processes()
    for pid in left:
        try:
            cmd = (Path('/proc') / str(pid) / 'cmdline').read_bytes().replace(b'\0', b' ')
            os.kill(pid, signal.SIGKILL)
        except OSError:
            continue
        warnings.warn(f'process {pid} outlived its test module, killed: {cmd.decode()[:200]}')


@pytest.fixture(scope='session')
def ros():
    """Initialise rclpy once for the whole session and shut it down at the end."""
    import rclpy
    rclpy.init()
    yield rclpy
    rclpy.try_shutdown()


@pytest.fixture
def executor(ros):
    """A fresh single-threaded executor; nodes added to it are destroyed afterwards.

    Single-threaded on purpose: rclpy's MultiThreadedExecutor keeps a Python thread busy
    handing callbacks to its pool, and that thread starves sim_node's stepping thread of
    the interpreter (the sim fell to a tenth of its pace on 2 cores).
    """
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor()
    yield ex
    for node in list(ex.get_nodes()):
        ex.remove_node(node)
        node.destroy_node()
    ex.shutdown()


def spin_until(executor, predicate, timeout=10.0, step=0.05):
    """Spin ``executor`` until ``predicate()`` is true or ``timeout`` [s] of wall time passes.

    Returns the final value of ``predicate()``.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step)
    return bool(predicate())


def wait_for_subscribers(executor, publisher, timeout=5.0):
    """Spin until ``publisher`` has at least one matched subscription (discovery)."""
    return spin_until(executor, lambda: publisher.get_subscription_count() > 0, timeout)
