"""core.policy: the numpy actor controller_node acts with, equal to the torch model."""

import io
import json
import math
import zipfile

import numpy as np
import pytest

from mdp_planner import package_paths
from mdp_planner.core.policy import ActorPolicy, ModelLoadError, load_policy


@pytest.fixture(scope='module')
def shipped():
    """(the shipped torch model, the shipped actor file read back)."""
    from mdp_planner.core.td3 import TD3
    return TD3.load(str(package_paths.shipped_model())), \
        ActorPolicy.load(str(package_paths.shipped_actor()))


def test_the_shipped_actor_is_the_shipped_model(shipped):
    """Same weights, bounds and metadata; actions equal to float32 rounding."""
    model, actor = shipped
    for layer, (w, b) in zip(model.actor.net.layers, actor.layers):
        assert np.array_equal(layer.weight.detach().numpy(), w)
        assert np.array_equal(layer.bias.detach().numpy(), b)
    assert len(actor.layers) == len(model.actor.net.layers)
    assert actor.metadata == model.metadata and actor.num_timesteps == model.num_timesteps
    assert (actor.obs_dim, actor.act_dim) == (model.obs_dim, model.act_dim)
    obs = np.random.default_rng(0).uniform(-1.0, 1.0, (5000, actor.obs_dim))
    a, _ = actor.predict(obs)
    b, _ = model.predict(obs)
    assert a.shape == b.shape == (5000, 2) and np.abs(a - b).max() < 1e-5
    one, _ = actor.predict(obs[0])
    assert one.shape == (2,) and np.allclose(one, b[0], atol=1e-5)


def test_forward_pass_is_the_written_formula():
    rng = np.random.default_rng(1)
    layers = [(rng.normal(size=(3, 4)), rng.normal(size=4)),
              (rng.normal(size=(4, 2)), rng.normal(size=2))]
    actor = ActorPolicy(layers, low=[0.0, -2.0], high=[1.0, 2.0])
    x = rng.normal(size=3)
    h = np.maximum(x @ layers[0][0] + layers[0][1], 0.0)
    u = np.tanh(h @ layers[1][0] + layers[1][1])
    want = np.array([0.5 * (u[0] + 1.0), -2.0 + 2.0 * (u[1] + 1.0)])
    assert np.allclose(actor.predict(x)[0], want, atol=1e-5)


def test_save_and_load_round_trip(tmp_path, shipped):
    _, actor = shipped
    path = tmp_path / 'copy.npz'
    actor.save(str(path))
    back = load_policy(str(path))
    assert isinstance(back, ActorPolicy) and back.metadata == actor.metadata
    obs = np.linspace(-1.0, 1.0, actor.obs_dim)
    assert np.array_equal(back.predict(obs)[0], actor.predict(obs)[0])


def _arrays():
    """The shipped actor file's arrays, {name: array}."""
    with np.load(str(package_paths.shipped_actor())) as f:
        return {k: f[k] for k in f.files}


BAD = {
    'wrong_format': lambda a: a.update(format=np.array('something.else')),
    'newer_version': lambda a: a.update(version=np.array(99)),
    'missing_bias': lambda a: a.pop('b1'),
    'extra_array': lambda a: a.update(extra=np.zeros(3)),
    'nan_weight': lambda a: a['w0'].__setitem__((0, 0), math.nan),
    'float64_weights': lambda a: a.update(w0=a['w0'].astype(np.float64)),
    'layers_do_not_chain': lambda a: a.update(w1=np.zeros((7, 128), np.float32)),
    'bounds_reversed': lambda a: a.update(low=np.array([1.0, 1.0], np.float32),
                                          high=np.array([-1.0, -1.0], np.float32)),
    'bounds_wrong_size': lambda a: a.update(low=np.zeros(3, np.float32)),
    'metadata_not_json': lambda a: a.update(metadata=np.array('{not json')),
    'metadata_a_list': lambda a: a.update(metadata=np.array('[1, 2]')),
    'object_array': lambda a: a.update(metadata=np.array([{'a': 1}], dtype=object)),
    'weights_3d': lambda a: a.update(w0=np.zeros((2, 2, 2), np.float32)),
}


@pytest.mark.parametrize('name', sorted(BAD))
def test_malformed_actor_files_are_refused(tmp_path, name):
    arrays = _arrays()
    BAD[name](arrays)
    path = tmp_path / f'{name}.npz'
    np.savez(path, **arrays)  # an object array is pickled here, and must not be read back
    with pytest.raises(ModelLoadError):
        ActorPolicy.load(str(path))


def test_files_that_are_not_actors_are_refused(tmp_path):
    with pytest.raises(ModelLoadError, match='does not exist'):
        ActorPolicy.load(str(tmp_path / 'none.npz'))
    junk = tmp_path / 'junk.npz'
    junk.write_bytes(b'\x00garbage' * 100)
    with pytest.raises(ModelLoadError, match='corrupt'):
        ActorPolicy.load(str(junk))


def test_a_vast_declared_layer_is_refused_before_it_is_read(tmp_path):
    """A .npy header may claim 10^10 weights in a tiny file: refused from the header."""
    header = {'descr': '<f4', 'fortran_order': False, 'shape': (100_000, 100_000)}
    npy = io.BytesIO()
    np.lib.format.write_array_header_1_0(npy, header)
    arrays = _arrays()
    path = tmp_path / 'vast.npz'
    with zipfile.ZipFile(path, 'w') as z:
        for k, v in arrays.items():
            if k == 'w0':
                z.writestr('w0.npy', npy.getvalue() + b'\x00' * 64)
                continue
            buf = io.BytesIO()
            np.save(buf, v)
            z.writestr(f'{k}.npy', buf.getvalue())
    with pytest.raises(ModelLoadError, match='shape'):
        ActorPolicy.load(str(path))
    bomb = tmp_path / 'bomb.npz'
    with zipfile.ZipFile(bomb, 'w', compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr('format.npy', b'\x00' * (300 * 2**20))  # 300 MB of zeros, ~300 KB
    assert bomb.stat().st_size < 2**20
    with pytest.raises(ModelLoadError, match='expands'):
        ActorPolicy.load(str(bomb))


def test_a_torch_file_goes_to_the_torch_loader(shipped):
    from mdp_planner.core.td3 import TD3
    assert isinstance(load_policy(str(package_paths.shipped_model())), TD3)
    assert json.dumps(shipped[1].metadata)  # plain values only
