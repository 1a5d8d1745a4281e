"""ament_python package definition for mdp_planner."""

import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'mdp_planner'


def tree(folder):
    """Return data_files entries installing ``folder`` under share/<pkg>/, keeping its layout."""
    entries = {}
    for path in glob.glob(os.path.join(folder, '**', '*'), recursive=True):
        if os.path.isfile(path):
            target = os.path.join('share', PACKAGE, os.path.dirname(path))
            entries.setdefault(target, []).append(path)
    return sorted(entries.items())


EXECUTABLES = {
    'map_node': 'mdp_planner.nodes.map_node:main',
    'planner_node': 'mdp_planner.nodes.planner_node:main',
    'decision_node': 'mdp_planner.nodes.decision_node:main',
    'controller_node': 'mdp_planner.nodes.controller_node:main',
    'sim_node': 'mdp_planner.nodes.sim_node:main',
    'navigator_node': 'mdp_planner.nodes.navigator_node:main',
    'stack': 'mdp_planner.bringup:main',
    'train': 'mdp_planner.tools.train:main',
    'render': 'mdp_planner.tools.render:main',
    'record_bag': 'mdp_planner.tools.bag:main',
    'live_view': 'mdp_planner.tools.live_view:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=[PACKAGE, PACKAGE + '.*']),
    package_data={PACKAGE: ['models/*.pt', 'models/*.npz', 'models/*.md']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
    ] + tree('config') + tree('launch'),
    install_requires=['setuptools'],
    zip_safe=False,
    maintainer='mdp_planner developers',
    maintainer_email='dev@mdp-planner.invalid',
    description='PRM + Dijkstra planner, MDP decision layer, TD3 controller, pybullet sim.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{name} = {target}' for name, target in EXECUTABLES.items()],
    },
)
