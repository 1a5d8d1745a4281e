"""The observation/action contract: layout, scaling, config round trip, the shipped model's."""

import numpy as np
import pytest

from mdp_planner import package_paths
from mdp_planner.core.observation import (ObservationConfig, action_to_command,
                                          build_observation, command_to_action,
                                          lidar_sectors, observation_bounds, set_target)


def test_observation_layout():
    angles = np.deg2rad(np.arange(360.0))
    ranges = np.full(360, np.inf)
    ranges[90] = 0.7  # on the left
    ranges[0] = np.nan  # erroneous: ignored
    ranges[180] = 0.0  # a driver's "no echo" below range_min: ignored
    ranges[270] = 0.12  # right at range_min: a real, close return
    obs = build_observation(ranges, angles, target_xy=(0.0, -0.5), v=0.11, omega=-2.84,
                            range_min=0.12)
    assert obs.shape == (29,) and obs.dtype == np.float32
    sectors = obs[:24]
    assert sectors[6] == pytest.approx(0.7 / 3.5)
    assert sectors[18] == pytest.approx(0.12 / 3.5)
    assert np.all(np.delete(sectors, [6, 18]) == 1.0)
    assert obs[24] == pytest.approx(0.5 / 1.0)  # over max_target_distance (1 m)
    assert obs[25] == pytest.approx(0.0, abs=1e-7) and obs[26] == pytest.approx(-1.0)
    assert obs[27] == pytest.approx(0.5) and obs[28] == pytest.approx(-1.0)
    # Sector 0 is centred on the heading: beams at -7 and +7 degrees both fall in it.
    near = np.full(360, np.inf)
    near[353] = 1.0
    assert lidar_sectors(near, angles)[0] == pytest.approx(1.0 / 3.5)
    near[353], near[8] = np.inf, 1.0
    assert lidar_sectors(near, angles)[1] == pytest.approx(1.0 / 3.5)
    low, high = observation_bounds(24)
    assert np.all((low <= obs) & (obs <= high)) and low[24] == 0.0 and low[25] == -1.0


def test_config_scales_the_observation():
    angles = np.deg2rad(np.arange(0.0, 360.0, 2.0))
    ranges = np.full(180, 3.0)
    config = ObservationConfig(n_sectors=8, max_target_distance=4.0, range_max=6.0,
                               max_linear=0.5, max_angular=1.0)
    obs = build_observation(ranges, angles, (3.0, 4.0), 0.25, 3.0, config)
    assert obs.shape == (config.size,) == (13,)
    assert np.allclose(obs[:8], 0.5)
    assert obs[8] == 1.0  # 5 m away: clipped
    assert obs[9:11] == pytest.approx([0.6, 0.8])
    assert obs[11] == pytest.approx(0.5) and obs[12] == 1.0
    binner = config.binner(angles)
    assert np.array_equal(build_observation(ranges, None, (3.0, 4.0), 0.25, 3.0, config,
                                            binner=binner), obs)
    # set_target rewrites only the target entries, exactly as build_observation writes them.
    moved = set_target(obs.copy(), (0.0, 2.0), config)
    assert np.array_equal(moved, build_observation(ranges, angles, (0.0, 2.0), 0.25, 3.0,
                                                   config))
    assert np.array_equal(np.delete(moved, [8, 9, 10]), np.delete(obs, [8, 9, 10]))
    assert tuple(set_target(obs.copy(), (0.0, 0.0), config)[8:11]) == (0.0, 1.0, 0.0)


def test_action_mapping_round_trip():
    assert action_to_command([-1.0, 0.0]) == (0.0, 0.0)
    assert action_to_command([1.0, -1.0]) == pytest.approx((0.22, -2.84))
    assert action_to_command([5.0, 5.0]) == pytest.approx((0.22, 2.84))
    assert action_to_command([-1.0, 0.0], allow_reverse=True) == pytest.approx((-0.22, 0.0))
    for reverse in (False, True):
        a = np.array([0.3, -0.6], dtype=np.float32)
        v, w = action_to_command(a, allow_reverse=reverse)
        assert np.allclose(command_to_action(v, w, allow_reverse=reverse), a, atol=1e-6)


def test_config_dict_round_trip_and_older_metadata():
    config = ObservationConfig(n_sectors=12, max_target_distance=5.0)
    assert ObservationConfig.from_dict(config.to_dict()) == config
    # A model file without the key (or with keys this code does not know) gets defaults.
    assert ObservationConfig.from_dict(None) == ObservationConfig()
    assert ObservationConfig.from_dict({'n_sectors': 12, 'future': 1}).n_sectors == 12
    with pytest.raises(ValueError):
        ObservationConfig(n_sectors=0).binner([0.0])


def test_shipped_model_metadata_is_the_default_config():
    """The one set of defaults is what the shipped model was trained with."""
    from mdp_planner.core.td3 import read_model_file
    path = package_paths.shipped_model()
    assert path.is_file() and path.parent.name == 'models'
    meta = read_model_file(str(path))['metadata']['obs']
    assert meta == ObservationConfig().to_dict()
    assert ObservationConfig.from_dict(meta) == ObservationConfig()
