"""
The multilayer perceptron of ``MlpPolicy`` as an :class:`~sb3_mistransfer.common.distributions.OutputMap`: outputs
and vector-Jacobian products at any flat parameter vector, in float64 torch, for numpy callers.

The network is a template (``torch.func.functional_call`` evaluates it at given parameters), so the parameters of
many behaviour policies are evaluated at once (``torch.func.vmap`` over the stacked vectors) and a gradient over
many samples is one backward pass. Rows are processed in chunks, so memory stays bounded for any amount of data.

Architecture (SB3's conventions): ``net_arch`` hidden layers of ``activation_fn``, then a linear output layer;
parameters are flattened in the module's order (``torch.nn.utils.parameters_to_vector``).
"""

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch as th
from scipy.special import expit
from torch import nn
from torch.func import functional_call, grad, vmap

from sb3_mistransfer.common.distributions import BoundOutputs, CotangentFn, OutputMap

DEFAULT_NET_ARCH = (64, 64)
DEFAULT_ACTIVATION = "tanh"
#: activation names (and the torch classes they stand for: ``activation_fn=torch.nn.Tanh`` is ``"tanh"``)
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "leaky_relu": nn.LeakyReLU,
    "sigmoid": nn.Sigmoid,
    "identity": nn.Identity,
}
#: the same activations on numpy arrays (torch's defaults: ELU alpha 1, LeakyReLU slope 0.01)
_NUMPY_ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "tanh": np.tanh,
    "relu": lambda x: np.maximum(x, 0.0),
    "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))),
    "leaky_relu": lambda x: np.where(x > 0, x, 0.01 * x),
    "sigmoid": expit,
    "identity": lambda x: x,
}
#: floats per chunk of activations (rows x widest layer x parameter sets): bounds the memory of every call
_CHUNK_FLOATS = 2**22


def activation_name(activation: Any) -> str:
    """:return: the name of an activation given by name or as a torch class (``torch.nn.Tanh`` -> ``"tanh"``)"""
    if isinstance(activation, str) and activation in ACTIVATIONS:
        return activation
    for name, module in ACTIVATIONS.items():
        if activation is module:
            return name
    raise ValueError(f"unknown activation_fn {activation!r}; expected one of {sorted(ACTIVATIONS)} or their torch classes")


def check_net_arch(net_arch: Any) -> tuple[int, ...]:
    """:return: the hidden layer sizes as positive ints (SB3's list form)"""
    if isinstance(net_arch, dict):  # SB3's dict(pi=[...], vf=[...]): the policy part (there is no value function)
        net_arch = net_arch.get("pi", [])
    if isinstance(net_arch, str | bytes) or not isinstance(net_arch, Sequence):
        raise ValueError(f"net_arch must be a list of hidden layer sizes, got {net_arch!r}")
    sizes = tuple(net_arch)
    if not all(isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1 for n in sizes):
        raise ValueError(f"net_arch must be a list of positive integers, got {net_arch!r}")
    return tuple(int(n) for n in sizes)


def build_mlp(obs_dim: int, n_outputs: int, net_arch: Sequence[int], activation: str) -> nn.Sequential:
    """:return: the float64 network ``obs -> outputs`` (hidden layers of ``activation``, then a linear layer)"""
    layers: list[nn.Module] = []
    width = obs_dim
    for size in net_arch:
        layers += [nn.Linear(width, size), ACTIVATIONS[activation]()]
        width = size
    layers.append(nn.Linear(width, n_outputs))
    return nn.Sequential(*layers).to(th.float64)


class MlpMap(OutputMap):
    """
    ``f_theta(s)`` of an MLP with flat parameters ``theta``.

    :param obs_dim: input size
    :param n_outputs: output size
    :param net_arch: hidden layer sizes
    :param activation_fn: activation name (or torch class)
    """

    def __init__(
        self, obs_dim: int, n_outputs: int, net_arch: Sequence[int] = DEFAULT_NET_ARCH, activation_fn: Any = DEFAULT_ACTIVATION
    ) -> None:
        self.obs_dim = int(obs_dim)
        self.n_outputs = int(n_outputs)
        self.net_arch = check_net_arch(net_arch)
        self.activation = activation_name(activation_fn)
        self.module = build_mlp(self.obs_dim, self.n_outputs, self.net_arch, self.activation)
        for parameter in self.module.parameters():
            parameter.requires_grad_(False)
        self.shapes = [(name, p.shape) for name, p in self.module.named_parameters()]
        self.sizes = [int(np.prod(shape)) for _, shape in self.shapes]
        self.n_params = int(sum(self.sizes))
        self.widest = max((self.obs_dim, self.n_outputs, *self.net_arch))

    # -- flat vectors <-> the module's parameters --------------------------------------------------------------------

    def unflatten(self, theta: th.Tensor) -> dict[str, th.Tensor]:
        """:return: the module's parameters of a flat vector (views)"""
        out, start = {}, 0
        for (name, shape), size in zip(self.shapes, self.sizes, strict=True):
            out[name] = theta[start : start + size].view(shape)
            start += size
        return out

    def _forward(self, theta: th.Tensor, obs: th.Tensor) -> th.Tensor:
        return functional_call(self.module, self.unflatten(theta), (obs,))

    def _rows(self, n_rows: int, copies: int = 1) -> int:
        return max(1, _CHUNK_FLOATS // (self.widest * max(1, copies)))

    @staticmethod
    def _tensor(array: np.ndarray) -> th.Tensor:
        return th.as_tensor(np.ascontiguousarray(array, dtype=np.float64))

    # -- OutputMap ---------------------------------------------------------------------------------------------------

    def outputs(self, theta: np.ndarray, obs: np.ndarray) -> np.ndarray:
        params = self._tensor(self.check_params(theta))
        obs = np.asarray(obs, dtype=np.float64)
        flat = obs.reshape(-1, self.obs_dim)
        out = np.empty((flat.shape[0], self.n_outputs))
        step = self._rows(flat.shape[0])
        with th.no_grad():
            for start in range(0, flat.shape[0], step):
                out[start : start + step] = self._forward(params, self._tensor(flat[start : start + step])).numpy()
        return out.reshape(*obs.shape[:-1], self.n_outputs)

    def outputs_many(self, thetas: np.ndarray, obs: np.ndarray) -> np.ndarray:
        params = self._tensor(self.check_many(thetas))
        obs = np.asarray(obs, dtype=np.float64)
        flat = obs.reshape(-1, self.obs_dim)
        m = params.shape[0]
        out = np.empty((flat.shape[0], m, self.n_outputs))
        step = self._rows(flat.shape[0], m)
        many = vmap(self._forward, in_dims=(0, None))
        with th.no_grad():
            for start in range(0, flat.shape[0], step):
                chunk = many(params, self._tensor(flat[start : start + step]))  # (m, rows, k)
                out[start : start + step] = chunk.permute(1, 0, 2).numpy()
        return out.reshape(*obs.shape[:-1], m, self.n_outputs)

    def outputs_per_row(self, thetas: np.ndarray, index: np.ndarray, obs: np.ndarray) -> np.ndarray:
        thetas = self.check_many(thetas)
        index = np.asarray(index).reshape(-1)
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, self.obs_dim)
        out = np.empty((obs.shape[0], self.n_outputs))
        for k in np.unique(index):
            rows = np.flatnonzero(index == k)
            out[rows] = self.bind(thetas[k])(obs[rows])
        return out

    def vjp(self, theta: np.ndarray, obs: np.ndarray, cotangents: np.ndarray) -> np.ndarray:
        weights = np.asarray(cotangents, dtype=np.float64).reshape(-1, self.n_outputs)
        return self.vjp_with(theta, obs, lambda outputs, rows: weights[rows])

    def vjp_with(self, theta: np.ndarray, obs: np.ndarray, cotangent_of: CotangentFn) -> np.ndarray:
        params = self._tensor(self.check_params(theta)).clone().requires_grad_(True)
        flat = np.asarray(obs, dtype=np.float64).reshape(-1, self.obs_dim)
        total = th.zeros(self.n_params, dtype=th.float64)
        step = self._rows(flat.shape[0], 2)
        for start in range(0, flat.shape[0], step):
            rows = slice(start, min(start + step, flat.shape[0]))
            out = self._forward(params, self._tensor(flat[rows]))
            cotangents = cotangent_of(out.detach().numpy(), rows)
            (gradient,) = th.autograd.grad(out, params, grad_outputs=self._tensor(cotangents))
            total += gradient
        return total.numpy()

    def per_sample_vjp(self, theta: np.ndarray, obs: np.ndarray, cotangents: np.ndarray) -> np.ndarray:
        params = self._tensor(self.check_params(theta))
        obs = np.asarray(obs, dtype=np.float64)
        flat = obs.reshape(-1, self.obs_dim)
        weights = np.asarray(cotangents, dtype=np.float64).reshape(flat.shape[0], self.n_outputs)

        def contracted(p: th.Tensor, s: th.Tensor, c: th.Tensor) -> th.Tensor:
            return (self._forward(p, s[None]) * c[None]).sum()

        per_sample = vmap(grad(contracted), in_dims=(None, 0, 0))
        out = np.empty((flat.shape[0], self.n_params))
        step = max(1, _CHUNK_FLOATS // max(self.n_params, self.widest))
        for start in range(0, flat.shape[0], step):
            rows = slice(start, start + step)
            out[rows] = per_sample(params, self._tensor(flat[rows]), self._tensor(weights[rows])).numpy()
        return out.reshape(*obs.shape[:-1], self.n_params)

    def bind(self, theta: np.ndarray) -> BoundOutputs:
        # numpy matrix products: a rollout's one-state forward costs microseconds, torch's dispatch a millisecond
        params = self.check_params(theta)
        layers, start = [], 0
        for (_, shape), size in zip(self.shapes, self.sizes, strict=True):
            layers.append(params[start : start + size].reshape(shape).copy())
            start += size
        weights, biases = layers[0::2], layers[1::2]
        activation = _NUMPY_ACTIVATIONS[self.activation]

        def outputs(obs: np.ndarray) -> np.ndarray:
            obs = np.asarray(obs, dtype=np.float64)
            hidden = obs.reshape(-1, self.obs_dim)
            for layer, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
                hidden = hidden @ weight.T + bias
                if layer < len(weights) - 1:
                    hidden = activation(hidden)
            return hidden.reshape(*obs.shape[:-1], self.n_outputs)

        return outputs

    def config(self) -> dict[str, Any]:
        return {"net_arch": list(self.net_arch), "activation_fn": self.activation}

    def describe(self) -> str:
        return f"an MLP {self.obs_dim} -> {list(self.net_arch)} ({self.activation}) -> {self.n_outputs}"


__all__ = ["ACTIVATIONS", "DEFAULT_ACTIVATION", "DEFAULT_NET_ARCH", "MlpMap", "activation_name", "build_mlp", "check_net_arch"]
