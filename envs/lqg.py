"""Linear-quadratic Gaussian regulators (paper Section 6.1 and Appendix D.1).

``LQREnv`` is the n-dimensional task; ``LQG1DEnv`` is its scalar special case with the paper's defaults.

Dynamics: ``s' = clip(A s + B clip(a, ±max_action) + eps, ±max_state)`` componentwise, ``eps ~ N(0, noise_std² I)``;
reward ``-(sᵀ Q s + āᵀ R ā)``; ``s_0 ~ U[-initial_state_bound, initial_state_bound]^n``; never terminates.
"""

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import scipy.linalg
from gymnasium import spaces
from scipy.special import log_ndtr, ndtr

from envs.common import (
    BLACK,
    MisTransferEnv,
    TransitionModel,
    as_batch,
    canvas,
    check_matrix,
    check_scalar,
    deterministic_density_error,
    fill_disc,
    fill_rect,
    to_pixel,
)
from envs.streams import RandomSource

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)
# Observations at the state bound are the clipped outcomes (an atom); float64 round-off is tolerated.
_BOUND_RTOL = 1e-9


class LQRModel(TransitionModel):
    """
    Exact transition model of :class:`LQREnv`.

    The density of an observed component strictly inside ``(-max_state, max_state)`` is the Gaussian density;
    a component at ``±max_state`` (up to a relative round-off of 1e-9) carries the Gaussian tail mass
    (``log_ndtr``), a component beyond the bound has probability 0. Components are independent, so the
    log-density is the sum over components: a density w.r.t. Lebesgue-plus-atoms, exact for importance weights.

    :param A: ``(n, n)`` state matrix
    :param B: ``(n, m)`` input matrix
    :param noise_std: std of the additive Gaussian noise (0: deterministic, no density)
    :param max_state: state bound (componentwise clipping of ``s'``)
    :param max_action: action bound (componentwise clipping of ``a``)
    """

    row_parameters: ClassVar[Mapping[str, str]] = {"A": "_A", "B": "_B"}

    def __init__(self, A: Any, B: Any, noise_std: float = 0.3, max_state: float = 10.0, max_action: float = 8.0) -> None:
        a_mat = check_matrix("A", A, (None, None))
        if a_mat.shape[0] != a_mat.shape[1]:
            raise ValueError(f"A must be square, got shape {a_mat.shape}")
        b_mat = check_matrix("B", B, (a_mat.shape[0], None))
        super().__init__(obs_dim=a_mat.shape[0], act_dim=b_mat.shape[1])
        self._A = a_mat
        self._B = b_mat
        self.noise_std = check_scalar("noise_std", noise_std, nonnegative=True)
        self.max_state = check_scalar("max_state", max_state, positive=True)
        self.max_action = check_scalar("max_action", max_action, positive=True)

    @property
    def A(self) -> np.ndarray:
        """State matrix (a copy)."""
        return self._A.copy()

    @property
    def B(self) -> np.ndarray:
        """Input matrix (a copy)."""
        return self._B.copy()

    def params(self) -> dict[str, Any]:
        return {
            "A": self._A.tolist(),
            "B": self._B.tolist(),
            "noise_std": self.noise_std,
            "max_state": self.max_state,
            "max_action": self.max_action,
        }

    def clip_action(self, actions: np.ndarray) -> np.ndarray:
        """
        :param actions: ``(N, m)`` unclipped actions
        :return: the actions the dynamics see
        """
        return np.clip(actions, -self.max_action, self.max_action)

    def unclipped_mean(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """
        ``A s + B ā``, the mean before the state clipping.

        :param obs: ``(N, n)``
        :param actions: ``(N, m)`` unclipped actions
        :return: ``(N, n)``
        """
        s, a, _ = self._check(obs, actions)
        # Elementwise products and one reduction per row rather than BLAS products, whose rounding depends on the
        # batch size: a batched step then equals the single env's step bit for bit.
        state_part = (s[:, None, :] * self._A).sum(axis=2)
        action_part = (self.clip_action(a)[:, None, :] * self._B).sum(axis=2)
        return state_part + action_part

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        if self.noise_std == 0.0:
            raise deterministic_density_error("This LQR task")
        mu = self.unclipped_mean(obs, actions)
        s2 = as_batch("next_obs", next_obs, self.obs_dim, mu.shape[0])
        m, sd = self.max_state, self.noise_std
        tol = _BOUND_RTOL * m
        at_upper = s2 >= m - tol
        at_lower = s2 <= -m + tol
        inside = ~(at_upper | at_lower)
        z = np.where(inside, (s2 - mu) / sd, 0.0)
        logp = -0.5 * z**2 - np.log(sd) - _LOG_SQRT_2PI
        # Atoms at the bounds: P(mu + eps >= m) = Phi((mu - m)/sd), P(mu + eps <= -m) = Phi((-m - mu)/sd).
        logp = np.where(at_upper, log_ndtr((mu - m) / sd), logp)
        logp = np.where(at_lower, log_ndtr((-m - mu) / sd), logp)
        logp = np.where(np.abs(s2) > m + tol, -np.inf, logp)
        return logp.sum(axis=1)

    def mean(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Exact mean of the clipped Gaussian ``clip(A s + B ā + eps, ±max_state)``."""
        mu = self.unclipped_mean(obs, actions)
        m, sd = self.max_state, self.noise_std
        if sd == 0.0:
            return np.clip(mu, -m, m)
        lo, hi = (-m - mu) / sd, (m - mu) / sd
        pdf_lo, pdf_hi = np.exp(-0.5 * lo**2 - _LOG_SQRT_2PI), np.exp(-0.5 * hi**2 - _LOG_SQRT_2PI)
        # E[clip(X)] = m P(X > m) - m P(X < -m) + int_{-m}^{m} x dN(mu, sd²)
        return m * ndtr(-hi) - m * ndtr(lo) + mu * (ndtr(hi) - ndtr(lo)) + sd * (pdf_lo - pdf_hi)

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: RandomSource) -> np.ndarray:
        mu = self.unclipped_mean(obs, actions)
        eps = rng.standard_normal(mu.shape) * self.noise_std
        return np.clip(mu + eps, -self.max_state, self.max_state)


class LQG1DModel(LQRModel):
    """
    Transition model of :class:`LQG1DEnv`: :class:`LQRModel` with scalar ``A`` and ``B`` attributes.

    :param A: state coefficient
    :param B: input coefficient
    :param noise_std: std of the Gaussian noise
    :param max_state: state bound
    :param max_action: action bound
    """

    def __init__(
        self, A: float = 1.0, B: float = 1.0, noise_std: float = 0.3, max_state: float = 10.0, max_action: float = 8.0
    ) -> None:
        super().__init__([[check_scalar("A", A)]], [[check_scalar("B", B)]], noise_std, max_state, max_action)

    @property
    def A(self) -> float:  # type: ignore[override]
        """State coefficient."""
        return float(self._A[0, 0])

    @property
    def B(self) -> float:  # type: ignore[override]
        """Input coefficient."""
        return float(self._B[0, 0])

    def params(self) -> dict[str, Any]:
        return {**super().params(), "A": self.A, "B": self.B}


def _identity(n: int, scale: float = 1.0) -> list[list[float]]:
    return (scale * np.eye(n)).tolist()


class LQREnv(MisTransferEnv):
    """
    n-dimensional linear-quadratic Gaussian regulator with bounded states and actions.

    Defaults (2-D): ``A = B = I``, ``Q = R = 0.9 I``, i.e. two decoupled copies of the paper's 1-D target task.
    ``gamma = 0.99`` is the documented default discount (a class attribute, not a task parameter).

    :param A: ``(n, n)`` state matrix (nested lists or array)
    :param B: ``(n, m)`` input matrix
    :param Q: ``(n, n)`` symmetric positive semi-definite state cost
    :param R: ``(m, m)`` symmetric positive definite action cost
    :param noise_std: std of the Gaussian process noise (>= 0)
    :param max_state: state bound (> 0); observations are clipped componentwise to ``±max_state``
    :param max_action: action bound (> 0); actions are clipped componentwise to ``±max_action``
    :param initial_state_bound: ``s_0 ~ U[-b, b]^n`` with ``0 <= b <= max_state``
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012
    gamma = 0.99
    default_horizon = 20
    row_parameters: ClassVar[Mapping[str, str]] = {"Q": "Q", "R": "R"}
    transition_model: LQRModel

    def __init__(
        self,
        A: Any = None,
        B: Any = None,
        Q: Any = None,
        R: Any = None,
        noise_std: float = 0.3,
        max_state: float = 10.0,
        max_action: float = 8.0,
        initial_state_bound: float = 10.0,
        render_mode: str | None = None,
    ) -> None:
        super().__init__(render_mode)
        model = self._make_model(A, B, noise_std, max_state, max_action)
        n, m = model.obs_dim, model.act_dim
        q_mat = check_matrix("Q", _identity(n, 0.9) if Q is None else Q, (n, n))
        r_mat = check_matrix("R", _identity(m, 0.9) if R is None else R, (m, m))
        _check_cost("Q", q_mat, definite=False)
        _check_cost("R", r_mat, definite=True)
        self.initial_state_bound = check_scalar("initial_state_bound", initial_state_bound, nonnegative=True)
        if self.initial_state_bound > model.max_state:
            raise ValueError(f"initial_state_bound ({self.initial_state_bound}) must not exceed max_state ({model.max_state})")
        self.transition_model = model
        self.Q, self.R = q_mat, r_mat
        self.observation_space = spaces.Box(-model.max_state, model.max_state, shape=(n,), dtype=np.float64)
        self.action_space = spaces.Box(-model.max_action, model.max_action, shape=(m,), dtype=np.float32)
        self._task = self._make_task()

    def _make_model(self, A: Any, B: Any, noise_std: float, max_state: float, max_action: float) -> LQRModel:
        a_mat = check_matrix("A", _identity(2) if A is None else A, (None, None))
        return LQRModel(a_mat, _identity(a_mat.shape[0]) if B is None else B, noise_std, max_state, max_action)

    def _make_task(self) -> dict[str, Any]:
        model = self.transition_model
        return {
            "A": model._A.tolist(),
            "B": model._B.tolist(),
            "Q": self.Q.tolist(),
            "R": self.R.tolist(),
            "noise_std": model.noise_std,
            "max_state": model.max_state,
            "max_action": model.max_action,
            "initial_state_bound": self.initial_state_bound,
        }

    # -- MisTransferEnv ------------------------------------------------------------------------------------------
    def reward_fn(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        model = self.transition_model
        s, a, _ = model._check(obs, actions, next_obs)
        a_bar = model.clip_action(a)
        # Elementwise products and one reduction per row: the value does not depend on the batch size (a BLAS
        # product would), so the batched reward equals the one step returned bit for bit.
        state_cost = (s[:, :, None] * self.Q * s[:, None, :]).sum(axis=(1, 2))
        action_cost = (a_bar[:, :, None] * self.R * a_bar[:, None, :]).sum(axis=(1, 2))
        return -(state_cost + action_cost)

    def is_terminal(self, next_obs: np.ndarray) -> np.ndarray:
        return np.zeros(as_batch("next_obs", next_obs, self.transition_model.obs_dim).shape[0], dtype=bool)

    def initial_states(self, n: int, rng: RandomSource) -> np.ndarray:
        b = self.initial_state_bound
        return rng.uniform(-b, b, size=(n, self.transition_model.obs_dim))

    def _render_frame(self, state: np.ndarray) -> np.ndarray:
        # Schematic: one horizontal axis per state component, a dot for its value, a tick at 0.
        n = state.shape[0]
        img = canvas(100, 400)
        m = self.transition_model.max_state
        for i in range(n):
            row = int((i + 1) * 100 / (n + 1))
            fill_rect(img, row, row, 10, 389, BLACK)
            fill_rect(img, row - 4, row + 4, 199, 200, BLACK)
            fill_disc(img, row, 10 + to_pixel(float(state[i]), -m, m, 380), 5, (200, 30, 30))
        return img

    # -- closed forms (bounds assumed inactive) -------------------------------------------------------------------
    def _resolve(self, horizon: int | None, gamma: float | None) -> tuple[int, float]:
        t = self.horizon if horizon is None else horizon
        if int(t) != t or t < 0:
            raise ValueError(f"horizon must be a non-negative integer, got {horizon}")
        g = self.gamma if gamma is None else check_scalar("gamma", gamma)
        if not 0.0 <= g <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {g}")
        return int(t), g

    def _gain(self, theta: Any) -> np.ndarray:
        model = self.transition_model
        k = np.asarray(theta, dtype=np.float64)
        if k.size != model.act_dim * model.obs_dim:
            raise ValueError(f"theta must have {model.act_dim * model.obs_dim} entries (K is {model.act_dim}x{model.obs_dim})")
        if not np.all(np.isfinite(k)):
            raise ValueError("theta must be finite")
        return k.reshape(model.act_dim, model.obs_dim)

    def optimal_gain(self, gamma: float | None = None) -> Any:
        """
        Gain ``K*`` of the optimal infinite-horizon discounted controller ``a = K* s`` (bounds ignored).

        Solves the discounted Riccati equation as a standard one with ``sqrt(gamma) A``, ``sqrt(gamma) B``.

        :param gamma: discount (default ``self.gamma``)
        :return: ``(m, n)`` array
        """
        _, g = self._resolve(0, gamma)
        a_mat, b_mat = self.transition_model._A, self.transition_model._B
        p = scipy.linalg.solve_discrete_are(np.sqrt(g) * a_mat, np.sqrt(g) * b_mat, self.Q, self.R)
        return -np.linalg.solve(self.R + g * b_mat.T @ p @ b_mat, g * b_mat.T @ p @ a_mat)

    def _moments(self, theta: Any, policy_std: float, horizon: int | None, gamma: float | None) -> tuple[float, np.ndarray]:
        """
        ``J_T`` and its exact gradient by forward-mode differentiation of the second-moment recursion.

        ``Σ_{t+1} = M Σ_t Mᵀ + sigma_pi² B Bᵀ + sigma² I`` with ``M = A + B K``, ``Σ_0 = (b²/3) I``,
        ``E r_t = -tr((Q + Kᵀ R K) Σ_t) - sigma_pi² tr(R)``, ``J_T = Σ_{t<T} gamma^t E r_t``.
        """
        t_max, g = self._resolve(horizon, gamma)
        k = self._gain(theta)
        sp2 = check_scalar("policy_std", policy_std, nonnegative=True) ** 2
        model = self.transition_model
        a_mat, b_mat, q_mat, r_mat = model._A, model._B, self.Q, self.R
        n, m = model.obs_dim, model.act_dim
        m_mat = a_mat + b_mat @ k
        noise = sp2 * b_mat @ b_mat.T + model.noise_std**2 * np.eye(n)
        d_k = np.eye(m * n).reshape(m * n, m, n)  # dK / dθ_p, row-major
        d_m = b_mat @ d_k  # (p, n, n)
        w = q_mat + k.T @ r_mat @ k
        d_w = np.swapaxes(d_k, 1, 2) @ r_mat @ k + k.T @ r_mat @ d_k
        sigma = (self.initial_state_bound**2 / 3.0) * np.eye(n)
        d_sigma = np.zeros((m * n, n, n))
        ret, grad = 0.0, np.zeros(m * n)
        for t in range(t_max):
            disc = g**t
            ret += disc * (-np.trace(w @ sigma) - sp2 * np.trace(r_mat))
            grad += disc * (-np.einsum("pij,ji->p", d_w, sigma) - np.einsum("ij,pji->p", w, d_sigma))
            d_sigma = d_m @ sigma @ m_mat.T + m_mat @ d_sigma @ m_mat.T + m_mat @ sigma @ np.swapaxes(d_m, 1, 2)
            sigma = m_mat @ sigma @ m_mat.T + noise
        return ret, grad

    def expected_return(self, theta: Any, policy_std: float, horizon: int | None = None, gamma: float | None = None) -> float:
        """
        Exact ``J_T(θ)`` of ``a = K s + N(0, policy_std² I)`` (bounds assumed inactive).

        :param theta: ``K`` flattened row-major (``m * n`` entries)
        :param policy_std: policy standard deviation
        :param horizon: ``T`` (default: the registered ``max_episode_steps``)
        :param gamma: discount (default ``self.gamma``)
        :return: expected discounted return
        """
        return float(self._moments(theta, policy_std, horizon, gamma)[0])

    def return_gradient(self, theta: Any, policy_std: float, horizon: int | None = None, gamma: float | None = None) -> Any:
        """
        Exact ``dJ_T/dθ`` (same arguments as :meth:`expected_return`).

        :return: ``(m * n,)`` array
        """
        return self._moments(theta, policy_std, horizon, gamma)[1]


def _check_cost(name: str, mat: np.ndarray, definite: bool) -> None:
    if not np.allclose(mat, mat.T, rtol=1e-10, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    min_eig = float(np.linalg.eigvalsh(mat).min())
    if (definite and min_eig <= 0.0) or min_eig < -1e-12 * max(1.0, float(np.abs(mat).max())):
        raise ValueError(f"{name} must be positive {'definite' if definite else 'semi-definite'}")


class LQG1DEnv(LQREnv):
    """
    The paper's 1-D LQG: ``s' = clip(A s + B clip(a, ±8) + N(0, 0.3²), ±10)``, ``r = -0.9 s² - 0.9 ā²``,
    ``s_0 ~ U[-10, 10]``, ``T = 20``, ``gamma = 0.99``. Defaults are the target task ``A = B = 1``.

    :param A: state coefficient
    :param B: input coefficient
    :param noise_std: std of the Gaussian process noise
    :param max_state: state bound
    :param max_action: action bound
    :param initial_state_bound: ``s_0 ~ U[-b, b]``
    :param Q: state cost (>= 0)
    :param R: action cost (> 0)
    :param render_mode: ``None`` or ``"rgb_array"``
    """

    def __init__(
        self,
        A: float = 1.0,
        B: float = 1.0,
        noise_std: float = 0.3,
        max_state: float = 10.0,
        max_action: float = 8.0,
        initial_state_bound: float = 10.0,
        Q: float = 0.9,
        R: float = 0.9,
        render_mode: str | None = None,
    ) -> None:
        q, r = check_scalar("Q", Q, nonnegative=True), check_scalar("R", R, positive=True)
        super().__init__(A, B, [[q]], [[r]], noise_std, max_state, max_action, initial_state_bound, render_mode)

    def _make_model(self, A: Any, B: Any, noise_std: float, max_state: float, max_action: float) -> LQRModel:
        return LQG1DModel(A, B, noise_std, max_state, max_action)

    def _make_task(self) -> dict[str, Any]:
        model = self.transition_model
        return {
            "A": float(model._A[0, 0]),
            "B": float(model._B[0, 0]),
            "noise_std": model.noise_std,
            "max_state": model.max_state,
            "max_action": model.max_action,
            "initial_state_bound": self.initial_state_bound,
            "Q": float(self.Q[0, 0]),
            "R": float(self.R[0, 0]),
        }

    def optimal_gain(self, gamma: float | None = None) -> float:
        """
        :param gamma: discount (default ``self.gamma``)
        :return: the scalar discounted Riccati gain ``K*`` (-0.615251245663 for the default task)
        """
        return float(super().optimal_gain(gamma)[0, 0])

    def return_gradient(self, theta: Any, policy_std: float, horizon: int | None = None, gamma: float | None = None) -> float:
        """
        :param theta: scalar gain
        :param policy_std: policy standard deviation
        :param horizon: ``T`` (default 20)
        :param gamma: discount (default 0.99)
        :return: ``dJ_T/dθ`` as a float
        """
        return float(super().return_gradient(theta, policy_std, horizon, gamma)[0])
