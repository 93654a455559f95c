"""Shared cases and numerical helpers of the env tests.

This directory is deliberately not a package (no ``__init__.py``): a ``tests/envs`` package would shadow the
real ``envs`` package under pytest's default import mode. Pytest puts this directory on ``sys.path``, so the
test modules import this file as ``envs_testing`` (a name no other test directory uses).
"""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from scipy import stats

import envs  # noqa: F401  (registers the ids)

LQG1D = "mistransfer/LQG1D-v0"
LQR = "mistransfer/LQR-v0"
CARTPOLE = "mistransfer/ContinuousCartPole-v0"
DISCRETE_CARTPOLE = "mistransfer/DiscreteCartPole-v0"
MINIGOLF = "mistransfer/Minigolf-v0"

#: name -> (id, kwargs): every env flavour the checkers and the generic tests run on
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "lqg1d": (LQG1D, {}),
    "lqr": (LQR, {}),
    "cartpole": (CARTPOLE, {}),
    "cartpole_pseudo": (CARTPOLE, {"pseudo_likelihood_std": 0.3}),
    "discrete_cartpole": (DISCRETE_CARTPOLE, {}),
    "minigolf": (MINIGOLF, {}),
}

#: name -> (id, kwargs) of non-default tasks (every parameter changed)
OTHER_TASKS: dict[str, tuple[str, dict[str, Any]]] = {
    "lqg1d": (
        LQG1D,
        {
            "A": 0.8,
            "B": 1.2,
            "noise_std": 0.5,
            "max_state": 5.0,
            "max_action": 3.0,
            "initial_state_bound": 4.0,
            "Q": 1.5,
            "R": 0.3,
        },
    ),
    "lqr": (
        LQR,
        {
            "A": [[1.0, 0.1], [0.0, 0.9]],
            "B": [[1.0], [0.5]],
            "Q": [[1.0, 0.2], [0.2, 0.5]],
            "R": [[0.4]],
            "noise_std": 0.2,
            "max_state": 6.0,
            "max_action": 2.0,
            "initial_state_bound": 5.0,
        },
    ),
    "cartpole": (CARTPOLE, {"masscart": 0.8, "length": 0.3, "noise_std": 0.1}),
    "cartpole_pseudo": (CARTPOLE, {"masscart": 1.2, "length": 0.7, "pseudo_likelihood_std": 0.2}),
    "discrete_cartpole": (DISCRETE_CARTPOLE, {"masscart": 0.8, "length": 0.3, "noise_std": 0.1}),
    "minigolf": (MINIGOLF, {"putter_length": 0.7, "friction": 0.196, "hole_size": 0.15, "noise_std": 0.2}),
}

#: every (id, kwargs) above, named "default_<case>" / "other_<case>"
ALL_TASKS: dict[str, tuple[str, dict[str, Any]]] = {
    **{f"default_{k}": v for k, v in CASES.items()},
    **{f"other_{k}": v for k, v in OTHER_TASKS.items()},
}

#: (state, unclipped action) probes per family: near the state bounds, with out-of-range actions, mid-range.
#: LQG states are written for the default bound 10 and scaled to the task's ``max_state`` by ``probes``.
#: Discrete actions are action indices in a float array of width 1, as the learners' buffers store them.
PROBES: dict[str, list[tuple[list[float], list[float]]]] = {
    "lqg1d": [([9.0], [0.5]), ([0.5], [20.0]), ([-3.0], [-0.7])],
    # the action dimension is filled in by ``probes`` (2 for the default task, 1 for the other)
    "lqr": [([9.2, -9.6], [0.4]), ([0.0, 1.0], [12.0]), ([-2.0, 3.0], [-0.3])],
    "cartpole": [([0.1, -0.5, 0.05, 0.8], [0.3]), ([-1.0, 1.2, -0.15, -1.5], [-3.0]), ([0.0, 0.0, 0.0, 0.0], [1.0])],
    "discrete_cartpole": [([0.1, -0.5, 0.05, 0.8], [1.0]), ([-1.0, 1.2, -0.15, -1.5], [0.0]), ([0.0, 0.0, 0.0, 0.0], [1.0])],
    "minigolf": [([10.0], [2.0]), ([15.0], [7.0]), ([0.5], [0.4])],
}


def family(name: str) -> str:
    """
    :param name: a key of ``ALL_TASKS``/``CASES``
    :return: the key of ``PROBES`` (the longest one in ``name``: "discrete_cartpole", not "cartpole")
    """
    matches = [fam for fam in PROBES if fam in name]
    if not matches:
        raise KeyError(name)
    return max(matches, key=len)


def probes(name: str, env: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """
    Probe (state, action) pairs for one task, shaped for its spaces.

    :param name: a key of ``ALL_TASKS`` or ``CASES``
    :param env: the unwrapped env of that task
    :return: list of float64 ``(state, action)``
    """
    fam = family(name)
    scale = env.transition_model.max_state / 10.0 if fam in ("lqg1d", "lqr") else 1.0
    out = []
    for state, action in PROBES[fam]:
        s = scale * np.array(state, dtype=np.float64)
        if isinstance(env.action_space, gym.spaces.Discrete):
            a = np.array(action, dtype=np.float64)
        else:
            act_dim = env.action_space.shape[0]
            a = np.resize(np.array(action, dtype=np.float64), act_dim) * np.linspace(1.0, -1.0, act_dim)
        out.append((s, a))
    return out


def make_unwrapped(env_id: str, **kwargs: Any) -> Any:
    """
    :param env_id: registered id
    :param kwargs: task parameters
    :return: ``gym.make(env_id, **kwargs).unwrapped``
    """
    return gym.make(env_id, **kwargs).unwrapped


def wide_action(space: gym.spaces.Box | gym.spaces.Discrete, rng: np.random.Generator) -> Any:
    """
    :param space: action space
    :param rng: generator
    :return: a float64 action uniform on the box widened by its width on both sides (so often out of bounds); for a
        ``Discrete`` space a uniform action index as a numpy integer (gymnasium's convention; there is no "out of
        bounds" to clip, invalid indices are refused and tested apart)
    """
    if isinstance(space, gym.spaces.Discrete):
        return space.start + rng.integers(space.n)
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    width = high - low
    return rng.uniform(low - width, high + width)


def gauss_legendre_rule(edges: np.ndarray, nodes: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """
    Composite Gauss-Legendre rule.

    :param edges: increasing interval edges
    :param nodes: nodes per interval
    :return: ``(points, weights)``, flat
    """
    x, w = np.polynomial.legendre.leggauss(nodes)
    lo, hi = edges[:-1, None], edges[1:, None]
    return (0.5 * (hi - lo) * x + 0.5 * (hi + lo)).ravel(), (0.5 * (hi - lo) * w).ravel()


def integrate_intervals(f: Callable[[np.ndarray], np.ndarray], edges: np.ndarray, nodes: int = 32) -> np.ndarray:
    """
    :param f: vectorised integrand
    :param edges: increasing interval edges
    :param nodes: Gauss-Legendre nodes per interval
    :return: the integral of ``f`` over each ``[edges[i], edges[i + 1]]``
    """
    pts, wts = gauss_legendre_rule(edges, nodes)
    return (f(pts) * wts).reshape(len(edges) - 1, nodes).sum(axis=1)


def one_step_outcomes(env: Any, state: np.ndarray, action: np.ndarray, n: int, seed: int) -> np.ndarray:
    """
    Draw next states of the real env from a fixed ``(state, action)`` via ``reset(options=...)`` + ``step``.

    :param env: unwrapped env
    :param state: start state
    :param action: action given to ``step``
    :param n: number of draws
    :param seed: seed of the first reset (the later resets continue its stream)
    :return: ``(n, obs_dim)``
    """
    out = np.empty((n, state.shape[0]))
    env.reset(seed=seed, options={"initial_state": state})
    for i in range(n):
        env.reset(options={"initial_state": state})
        out[i] = env.step(action)[0]
    return out


def chi2_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    """
    Pearson chi-square goodness of fit.

    :param counts: observed counts per cell
    :param probs: model probabilities per cell (must sum to 1 up to quadrature error)
    :return: p-value
    """
    counts = np.asarray(counts, dtype=np.float64)
    expected = np.asarray(probs, dtype=np.float64) * counts.sum()
    assert expected.min() >= 5.0, "every cell needs >= 5 expected counts for the chi-square approximation"
    return float(stats.chisquare(counts, expected * counts.sum() / expected.sum()).pvalue)


# -- the paper's dynamics, rewards and terminations, written out independently of envs/ ---------------------------

#: (state, unclipped action) probes whose outcomes are never clipped to the state bounds (at least 6 noise s.d. away
#: in every task of ``ALL_TASKS``), so that the noise of a transition can be read back from it; some actions are out
#: of range (the dynamics clip them)
SPEC_PROBES: dict[str, list[tuple[list[float], list[float]]]] = {
    "lqg1d": [([-2.0], [20.0]), ([-1.0], [-0.7]), ([0.5], [0.3])],
    "lqr": [([0.0, 1.0], [12.0]), ([-2.0, 3.0], [-0.3])],
    "cartpole": PROBES["cartpole"],
    "discrete_cartpole": PROBES["discrete_cartpole"],
    "minigolf": PROBES["minigolf"],
}
_TAU, _GRAVITY, _POLE_MASS, _FORCE = 0.02, 9.8, 0.1, 30.0  # cart-pole (Sutton-Barto, paper Appendix D.2)
_DISCRETE_FORCE = 10.0  # the discrete cart-pole pushes with -10 (action 0) or +10 (action 1), as gymnasium's CartPole
_BALL_RADIUS, _G_MINIGOLF = 0.02135, 9.81  # minigolf (Appendix D.3)


def spec_probes(name: str, env: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """:return: the ``SPEC_PROBES`` of task ``name`` shaped for its spaces (as :func:`probes`, without scaling)."""
    out = []
    if not env.action_space.shape:  # Discrete: the action is an index
        return [
            (np.array(state, dtype=np.float64), np.array(action, dtype=np.float64))
            for state, action in SPEC_PROBES[family(name)]
        ]
    act_dim = env.action_space.shape[0]
    for state, action in SPEC_PROBES[family(name)]:
        a = np.resize(np.array(action, dtype=np.float64), act_dim) * np.linspace(1.0, -1.0, act_dim)
        out.append((np.array(state, dtype=np.float64), a))
    return out


def _lqr_matrices(task: dict[str, Any]) -> tuple[np.ndarray, ...]:
    """A, B, Q, R of an LQG1D / LQR task as 2-D arrays."""
    return tuple(np.atleast_2d(np.asarray(task[key], dtype=np.float64)) for key in ("A", "B", "Q", "R"))


def _cartpole_drift(task: dict[str, Any], s: np.ndarray, a: np.ndarray, discrete: bool = False) -> np.ndarray:
    """Noise-free Euler step of the Sutton-Barto cart-pole (positions move with the old velocities)."""
    x, x_dot, theta, theta_dot = s.T
    force = _DISCRETE_FORCE * (2.0 * a[:, 0] - 1.0) if discrete else _FORCE * np.clip(a[:, 0], -1.0, 1.0)
    total = task["masscart"] + _POLE_MASS
    half_length = task["length"]
    temp = (force + _POLE_MASS * half_length * theta_dot**2 * np.sin(theta)) / total
    theta_acc = (_GRAVITY * np.sin(theta) - np.cos(theta) * temp) / (
        half_length * (4.0 / 3.0 - _POLE_MASS * np.cos(theta) ** 2 / total)
    )
    x_acc = temp - _POLE_MASS * half_length * theta_acc * np.cos(theta) / total
    return np.stack([x + _TAU * x_dot, x_dot + _TAU * x_acc, theta + _TAU * theta_dot, theta_dot + _TAU * theta_acc], axis=1)


def _minigolf_deceleration(task: dict[str, Any]) -> float:
    return 5.0 / 7.0 * task["friction"] * _G_MINIGOLF


def spec_reward(env_id: str, task: dict[str, Any], s: np.ndarray, a: np.ndarray, s2: np.ndarray) -> np.ndarray:
    """
    The paper's reward of ``(N,)`` transitions: LQG/LQR ``-(s'Qs + ā'Rā)`` with ``ā`` the clipped action; cart-pole 1;
    minigolf -1 short (``x' > 0``), 0 holed (``x' >= -(2D - r_b)^2 g / (4 r_b d)``), -100 lost.
    """
    if env_id in (LQG1D, LQR):
        _, _, q, r = _lqr_matrices(task)
        a_bar = np.clip(a, -task["max_action"], task["max_action"])
        return -(np.einsum("ni,ij,nj->n", s, q, s) + np.einsum("ni,ij,nj->n", a_bar, r, a_bar))
    if env_id in (CARTPOLE, DISCRETE_CARTPOLE):
        return np.ones(s.shape[0])
    x2 = s2[:, 0]
    holed = (
        -((2.0 * task["hole_size"] - _BALL_RADIUS) ** 2) * _G_MINIGOLF / (4.0 * _BALL_RADIUS * _minigolf_deceleration(task))
    )
    return np.where(x2 > 0.0, -1.0, np.where(x2 >= holed, 0.0, -100.0))


def spec_terminal(env_id: str, s2: np.ndarray) -> np.ndarray:
    """Termination of ``(N,)`` next states: never (LQG), |x| > 2.4 or |angle| > 12 degrees (cart-pole), x' <= 0 (minigolf)."""
    if env_id in (LQG1D, LQR):
        return np.zeros(s2.shape[0], dtype=bool)
    if env_id in (CARTPOLE, DISCRETE_CARTPOLE):
        return (np.abs(s2[:, 0]) > 2.4) | (np.abs(s2[:, 2]) > 12.0 * 2.0 * np.pi / 360.0)
    return s2[:, 0] <= 0.0


def spec_noise(
    env_id: str, task: dict[str, Any], s: np.ndarray, a: np.ndarray, s2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, Any]:
    """
    Read the noise back from ``(N,)`` transitions of unclipped outcomes, with the paper's dynamics.

    :return: ``(noise, residual, law)``: the noise of each stochastic coordinate ``(N, k)``; the residual of the
        deterministic coordinates ``(N, j)`` (zero for correct dynamics); the law the noise follows (scipy)
    """
    if env_id in (LQG1D, LQR):
        a_mat, b_mat, _, _ = _lqr_matrices(task)
        a_bar = np.clip(a, -task["max_action"], task["max_action"])
        noise = (s2 - s @ a_mat.T - a_bar @ b_mat.T) / task["noise_std"]
        return noise, np.zeros((s.shape[0], 0)), stats.norm()
    if env_id in (CARTPOLE, DISCRETE_CARTPOLE):
        drift = _cartpole_drift(task, s, a, discrete=env_id == DISCRETE_CARTPOLE)
        if task.get("pseudo_likelihood_std") is not None:  # deterministic steps
            return np.zeros((s.shape[0], 0)), s2 - drift, stats.norm()
        return (s2 - drift)[:, [1, 3]] / task["noise_std"], (s2 - drift)[:, [0, 2]], stats.norm()
    # x' = x - u^2 / (2 d), u = ā l (1 + eps), eps ~ N(0, sigma^2) truncated to [-1, 1]
    a_bar = np.clip(a[:, 0], 1e-5, 5.0)
    speed = np.sqrt(2.0 * _minigolf_deceleration(task) * (s[:, 0] - s2[:, 0]))
    sigma = task["noise_std"]
    eps = speed / (a_bar * task["putter_length"]) - 1.0
    return eps[:, None], np.zeros((s.shape[0], 0)), stats.truncnorm(-1.0 / sigma, 1.0 / sigma, scale=sigma)


def assert_follows(noise: np.ndarray, law: Any, label: Any) -> None:
    """
    Each column of ``noise`` has the distribution ``law``: Kolmogorov-Smirnov p > 1e-3, and its mean and variance
    within 4 standard errors of the law's (the variance check sees a noise std about 8% off with 1500 draws).
    """
    n = noise.shape[0]
    for d in range(noise.shape[1]):
        x = noise[:, d]
        assert stats.kstest(x, law.cdf).pvalue > 1e-3, (label, d)
        z_mean = (x.mean() - law.mean()) / (x.std(ddof=1) / np.sqrt(n))
        centred = (x - x.mean()) ** 2
        z_var = (centred.mean() - law.var()) / (centred.std(ddof=1) / np.sqrt(n))
        assert abs(z_mean) < 4.0 and abs(z_var) < 4.0, (label, d, z_mean, z_var)
