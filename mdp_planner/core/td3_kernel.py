"""The fast TD3 gradient step: :func:`..td3.autograd_update` with a hand-written backward.

:class:`FusedUpdate` computes the same losses and gradients as ``loss.backward()``, with
the kernels autograd calls in the same layouts (so the numbers are the same), but without
building a graph or allocating tensors: activations and gradients go to buffers allocated
once per batch size, weight gradients straight into ``.grad``. On the LunarLander networks
([400, 300], batch 256, one thread) an update took 1.11-1.18x less CPU time than with
autograd in three runs (``benchmarks/td3.py --parts update``). :func:`subnormals_flushed`
is the other CPU speed measure.
"""

from __future__ import annotations

import contextlib
from typing import Optional

import torch


def subnormals_flushed(enabled: bool = True):
    """Treat subnormal floats (below 1.2e-38) as zero on this thread (x86 FTZ/DAZ) inside.

    Early in training, gradient products of nearly dead units pass through subnormal
    values, and an x86 core takes a slow path for each one: updates ran 1.2-1.6x slower
    for thousands of steps on LunarLander. Flushing changes a result only where it would
    have been subnormal. The previous mode is restored afterwards (a no-op where torch
    cannot set it).
    """
    return _flushed() if enabled else contextlib.nullcontext()


@contextlib.contextmanager
def _flushed():
    was_on = torch.tensor(1e-39).item() == 0.0  # a subnormal constant reads 0 when on
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(was_on)


def _relu_backward(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """dL/dz from dL/dy for y = relu(z), in place in ``grad`` (autograd's own kernel)."""
    return torch.ops.aten.threshold_backward.grad_input(grad, out, 0, grad_input=grad)


class FusedUpdate:
    """One TD3 gradient step on an ``Actor`` and a ``TwinCritic`` of :mod:`..td3`, by hand.

    Called like :func:`~mdp_planner.core.td3.autograd_update`, it leaves the same
    parameters. It relies on the networks' structure: an MLP is ``.layers`` of affine
    layers ``y = x W + b`` (W stored (in, out)) with ReLU between them, the actor is
    ``tanh(net(s))``, each critic sees ``cat([s, a])``.
    """

    def __init__(self):
        self._buffers = {}  # (mlp, batch rows, device) -> (layer outputs, input gradients)

    def __call__(self, actor, critic, actor_optimizer, critic_optimizer, obs: torch.Tensor,
                 actions: torch.Tensor, target_q: torch.Tensor, update_actor: bool):
        """Critic step on MSE(Q1, y) + MSE(Q2, y), then (if ``update_actor``) actor step."""
        n = obs.shape[0]
        with torch.no_grad():
            # d/dQ_k of sum_k mean((Q_k - y)^2) is 2 (Q_k - y) / n.
            x = torch.cat([obs, actions], dim=1)
            for q_net in critic.q_nets:
                q = self._forward(q_net, x)
                self._backward(q_net, x, (q - target_q).mul_(2.0 / n))
            critic_optimizer.step()
            if not update_actor:
                return
            # d/dQ1 of -mean(Q1(s, mu(s))) is -1/n; it flows through Q1 to the action only
            # (autograd would also fill the critic's weight gradients, which nothing reads).
            mu = self._forward(actor.net, obs).tanh_()
            x = torch.cat([obs, mu], dim=1)
            q1 = critic.q_nets[0]
            q = self._forward(q1, x)
            grad_x = self._backward(q1, x, torch.full_like(q, -1.0 / n), weight_grads=False,
                                    input_grad=True)
            grad_mu = grad_x[:, obs.shape[1]:]
            self._backward(actor.net, obs, torch.ops.aten.tanh_backward(grad_mu, mu))
            actor_optimizer.step()

    def _buffers_for(self, mlp, n: int):
        key = (mlp, n, mlp.layers[0].weight.device)
        if key not in self._buffers:
            w = [layer.weight for layer in mlp.layers]
            self._buffers[key] = ([x.new_empty(n, x.shape[1]) for x in w],
                                  [x.new_empty(n, x.shape[0]) for x in w])
        return self._buffers[key]

    def _forward(self, mlp, x: torch.Tensor) -> torch.Tensor:
        """``mlp(x)`` keeping every layer's output for :meth:`_backward`.

        Returns the last layer's output buffer; the next call on ``mlp`` overwrites it.
        """
        outs, _ = self._buffers_for(mlp, x.shape[0])
        last = len(mlp.layers) - 1
        for i, layer in enumerate(mlp.layers):
            torch.addmm(layer.bias, x, layer.weight, out=outs[i])
            if i < last:
                outs[i].relu_()
            x = outs[i]
        return x

    def _backward(self, mlp, x: torch.Tensor, grad: torch.Tensor, weight_grads: bool = True,
                  input_grad: bool = False) -> Optional[torch.Tensor]:
        """Backpropagate ``grad`` = dL/d(output) of the last :meth:`_forward` of ``mlp`` on x.

        dW = x^T g, db = sum g, dx = g W^T, then the ReLU mask. Writes dL/dW and dL/db
        into the layers' ``.grad`` unless ``weight_grads`` is False (the weights are
        constants, as the critic is in the actor step); returns dL/dx when ``input_grad``.
        """
        outs, grads_in = self._buffers_for(mlp, x.shape[0])
        for i in range(len(mlp.layers) - 1, -1, -1):
            layer = mlp.layers[i]
            layer_in = outs[i - 1] if i else x
            if weight_grads:
                if layer.weight.grad is None:
                    layer.weight.grad = torch.empty_like(layer.weight)
                    layer.bias.grad = torch.empty_like(layer.bias)
                torch.mm(layer_in.t(), grad, out=layer.weight.grad)
                torch.sum(grad, 0, out=layer.bias.grad)
            if i == 0 and not input_grad:
                return None
            grad = torch.mm(grad, layer.weight.t(), out=grads_in[i])
            if i:
                grad = _relu_backward(grad, layer_in)
        return grad
