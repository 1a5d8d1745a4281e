"""Where the package's data lives (share directory or source tree), and its default scene.

Under colcon (``ros2 run``) config files are in ``share/mdp_planner`` found through the
ament index; in a pip editable install they are beside the source. The learned models are
package data beside this module. Nothing here imports rclpy.
"""

from pathlib import Path

PACKAGE = 'mdp_planner'
SOURCE_ROOT = Path(__file__).resolve().parents[1]
#: [m, m, rad] the robot's start on the embedded default map (free, facing +x); the
#: default of sim_node's ``start_pose``, planner_node's ``start`` and the stack's --start
DEFAULT_START_POSE = (-2.0, -0.5, 0.0)


def share_dir() -> Path:
    """Directory holding ``config/`` and ``launch/`` (share dir if installed, else source)."""
    try:
        from ament_index_python.packages import (PackageNotFoundError,
                                                 get_package_share_directory)
        try:
            return Path(get_package_share_directory(PACKAGE))
        except (PackageNotFoundError, ValueError, LookupError, OSError):
            pass
    except ImportError:
        pass
    return SOURCE_ROOT


def config_path(*parts) -> Path:
    """A file under the package's ``config/`` directory."""
    return share_dir().joinpath('config', *parts)


def default_map() -> Path:
    """The embedded default map (TurtleBot3 sandbox, map_server YAML)."""
    return config_path('maps', 'tb3_sandbox.yaml')


def default_params() -> Path:
    """The stack's one ROS parameter file."""
    return config_path('params.yaml')


def shipped_parameters(node: str) -> dict:
    """``node``'s values in :func:`default_params`: the shared ``/**`` section, its own over it."""
    import yaml
    doc = yaml.safe_load(default_params().read_text())
    values = dict(doc.get('/**', {}).get('ros__parameters', {}))
    values.update(doc.get(f'/**/{node}', {}).get('ros__parameters', {}))
    return values


def shipped_model() -> Path:
    """The shipped TD3 local controller (package data), what ``train`` writes by default."""
    return Path(__file__).resolve().parent / 'models' / 'local_controller_td3.pt'


def shipped_actor() -> Path:
    """The shipped model's actor alone (numpy arrays: acting with it needs no torch)."""
    return shipped_model().with_suffix('.npz')


def controller_model() -> Path:
    """controller_node's model for an empty ``model_path``: the .pt, or the .npz without torch.

    The numpy actor spares the 1.6 s torch import, but with it the stack's first goal went
    out before the nodes had all matched each other, and drives from a cold start took a
    median 4.5 % longer (docs/benchmarks.md); the torch load gave them that time.
    """
    import importlib.util
    try:
        have_torch = importlib.util.find_spec('torch') is not None
    except (ImportError, ValueError):
        have_torch = False
    return shipped_model() if have_torch else shipped_actor()
