"""A trained TD3 actor as numpy arrays: what a controller acts with, without torch.

:meth:`mdp_planner.core.td3.TD3.save` writes the training format (a torch file);
:meth:`ActorPolicy.save` writes the actor alone, as an ``.npz`` of its layers (``W``
stored (in, out), as the torch actor keeps it), the action bounds and the metadata (JSON).
:meth:`ActorPolicy.predict` runs ``tanh(relu(... relu(x W0 + b0) ...) Wn + bn)`` with
numpy, so a process that only acts needs neither torch nor its ~1.6 s import.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from typing import Callable, Optional, Sequence

import numpy as np

FORMAT = 'mdp_planner.actor'
FORMAT_VERSION = 1
SUFFIX = '.npz'
MAX_LAYERS = 16               # affine layers an actor file may hold
MAX_LAYER_WIDTH = 65536       # units in one layer
MAX_PARAMETERS = 50_000_000   # weights of one actor (200 MB float32)
MAX_FILE_BYTES = 256 * 2**20  # an actor file larger than this is not read


class ModelLoadError(ValueError):
    """A model file is missing, unreadable or not a model this package wrote."""


class ActorPolicy:
    """The deterministic policy ``mu(s)`` of a TD3 actor, in numpy float32.

    ``layers`` are ``(W (in, out), b (out,))`` pairs with ReLU between them and tanh after
    the last; the output in [-1, 1] is scaled to the action Box ``[low, high]``. Same
    ``predict`` as :class:`~mdp_planner.core.td3.TD3` (stable-baselines3's).
    """

    def __init__(self, layers: Sequence, low, high, metadata: Optional[dict] = None,
                 num_timesteps: int = 0):
        self.layers = [(np.asarray(w, dtype=np.float32), np.asarray(b, dtype=np.float32))
                       for w, b in layers]
        self._low = np.asarray(low, dtype=np.float32)
        self._high = np.asarray(high, dtype=np.float32)
        self.metadata = dict(metadata or {})
        self.num_timesteps = int(num_timesteps)
        self.obs_dim = int(self.layers[0][0].shape[0])
        self.act_dim = int(self.layers[-1][0].shape[1])

    @classmethod
    def from_td3(cls, model) -> 'ActorPolicy':
        """The actor of a :class:`~mdp_planner.core.td3.TD3` ``model`` (weights copied)."""
        layers = [(layer.weight.detach().cpu().numpy().copy(),
                   layer.bias.detach().cpu().numpy().copy())
                  for layer in model.actor.net.layers]
        return cls(layers, model._low, model._high, model.metadata, model.num_timesteps)

    def predict(self, obs, deterministic: bool = True):
        """``(action, None)``: the action for ``obs`` (one or a batch) in the Box's units.

        Always deterministic (an acting copy has no exploration noise).
        """
        x = np.asarray(obs, dtype=np.float32)
        single = x.ndim == 1
        x = x.reshape(-1, self.obs_dim)
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            x = np.maximum(x, 0.0) if i < last else np.tanh(x)
        a = self._low + 0.5 * (x + 1.0) * (self._high - self._low)
        return (a[0] if single else a), None

    # ------------------------------------------------------------------ files
    def save(self, path: str):
        """Write the actor to ``path`` (``.npz``) atomically (a temporary file, renamed)."""
        arrays = {'format': np.array(FORMAT), 'version': np.array(FORMAT_VERSION),
                  'low': self._low, 'high': self._high,
                  'num_timesteps': np.array(self.num_timesteps, dtype=np.int64),
                  'metadata': np.array(json.dumps(self.metadata, sort_keys=True))}
        for i, (w, b) in enumerate(self.layers):
            arrays[f'w{i}'], arrays[f'b{i}'] = w, b
        write_atomically(path, lambda f: np.savez(f, **arrays))

    @classmethod
    def load(cls, path: str) -> 'ActorPolicy':
        """Read a file written by :meth:`save`; :class:`ModelLoadError` for anything else.

        Nothing in the file is unpickled or executed, and sizes are checked before the
        arrays are read: a crafted file can only be refused.
        """
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise ModelLoadError(f'model file {path!r} does not exist')
        if os.path.getsize(path) > MAX_FILE_BYTES:
            raise ModelLoadError(f'{path}: larger than {MAX_FILE_BYTES} bytes')
        try:
            with np.load(path, allow_pickle=False) as f:
                if sum(info.file_size for info in f.zip.infolist()) > MAX_FILE_BYTES:
                    raise ModelLoadError(f'{path}: expands to more than {MAX_FILE_BYTES} '
                                         'bytes')
                names = set(f.files)
                if 'format' not in names or str(f['format']) != FORMAT:
                    raise ModelLoadError(f'{path}: not an actor file ({FORMAT})')
                if int(f['version']) != FORMAT_VERSION:
                    raise ModelLoadError(f'{path}: actor file version {int(f["version"])}, '
                                         f'this package reads {FORMAT_VERSION}')
                n = sum(1 for k in names if k.startswith('w'))
                if not 1 <= n <= MAX_LAYERS or names != _names(n):
                    raise ModelLoadError(f'{path}: unexpected arrays {sorted(names)[:20]}')
                _check_sizes(path, f, n)
                layers = [(f[f'w{i}'], f[f'b{i}']) for i in range(n)]
                low, high = f['low'], f['high']
                metadata = json.loads(str(f['metadata']))
                steps = int(f['num_timesteps'])
        except ModelLoadError:
            raise
        except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile,
                EOFError) as exc:
            raise ModelLoadError(f'{path}: unreadable or corrupt actor file '
                                 f'({type(exc).__name__}: {exc})') from exc
        _check_layers(path, layers, low, high, metadata)
        return cls(layers, low, high, metadata, steps)


def write_atomically(path: str, write: Callable):
    """Write a file by ``write(binary file)`` to a temporary file beside ``path``, then rename.

    A reader never sees half a file, and a failed write leaves the old one.
    """
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix='.' + os.path.basename(path) + '.', dir=folder)
    try:
        with os.fdopen(fd, 'wb') as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp creates the file private (0600); give it the permissions of a plain new
        # file, so an installed model is readable.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _names(n: int) -> set:
    return ({'format', 'version', 'low', 'high', 'num_timesteps', 'metadata'}
            | {f'w{i}' for i in range(n)} | {f'b{i}' for i in range(n)})


def _check_sizes(path, f, n):
    """Refuse before reading: every layer's shape from the archive's headers alone."""
    total = 0
    for i in range(n):
        shape = _header_shape(f, f'w{i}')
        if len(shape) != 2 or not all(0 < d <= MAX_LAYER_WIDTH for d in shape):
            raise ModelLoadError(f'{path}: layer {i} has shape {shape}')
        total += shape[0] * shape[1]
    if total > MAX_PARAMETERS:
        raise ModelLoadError(f'{path}: {total} weights, more than {MAX_PARAMETERS}')


def _header_shape(f, name) -> tuple:
    """The shape in the ``.npy`` header of ``name`` inside the open NpzFile ``f``."""
    fmt = np.lib.format
    with f.zip.open(name + '.npy') as member:
        major, _ = fmt.read_magic(member)
        read = fmt.read_array_header_1_0 if major == 1 else fmt.read_array_header_2_0
        shape, _, _ = read(member)
    return tuple(int(d) for d in shape)


def _check_layers(path, layers, low, high, metadata):
    """Raise ModelLoadError unless the layers chain, are finite float32 and the bounds fit."""
    if not isinstance(metadata, dict):
        raise ModelLoadError(f'{path}: the metadata is not a mapping')
    prev = None
    for i, (w, b) in enumerate(layers):
        if w.dtype != np.float32 or b.dtype != np.float32:
            raise ModelLoadError(f'{path}: layer {i} is not float32')
        if b.shape != (w.shape[1],) or (prev is not None and w.shape[0] != prev):
            raise ModelLoadError(f'{path}: layer {i} ({w.shape}, {b.shape}) does not chain')
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise ModelLoadError(f'{path}: layer {i} has non-finite weights')
        prev = w.shape[1]
    if low.shape != (prev,) or high.shape != (prev,) or not (
            np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
        raise ModelLoadError(f'{path}: action bounds {low!r:.60} / {high!r:.60} do not fit')


def load_policy(path: str):
    """The policy in ``path``: an :class:`ActorPolicy` for a ``.npz``, else a TD3 model.

    Any other file is read by :meth:`mdp_planner.core.td3.TD3.load`, which imports torch
    (ImportError where it is not installed). :class:`ModelLoadError` for a file that is
    not a model.
    """
    if os.fspath(path).endswith(SUFFIX):
        return ActorPolicy.load(path)
    from mdp_planner.core.td3 import TD3
    return TD3.load(path)
