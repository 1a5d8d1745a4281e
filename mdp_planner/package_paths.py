"""Where the package's data lives: the installed share directory or the source tree.

Under colcon (``ros2 run``) the files are in ``share/mdp_planner`` found through the ament
index; in a pip editable install they are beside the source. Nothing here imports rclpy.
"""

from pathlib import Path

PACKAGE = 'mdp_planner'
SOURCE_ROOT = Path(__file__).resolve().parents[1]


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


def model_dir() -> Path:
    """Directory of the shipped learned models (installed as package data)."""
    return Path(__file__).resolve().parent / 'models'
