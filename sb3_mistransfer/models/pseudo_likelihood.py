"""
Deterministic dynamics: a Gaussian pseudo-likelihood in place of a transition density that does not exist.

A deterministic transition ``s' = f(s, a)`` has no density, so the density ratio of two tasks is 0/0; a model
fitted to such transitions has a noise std near 0, and ratios between models then overflow (or depend only on how
well each model happens to fit). Following the authors of the paper (their deterministic cart-pole is weighted with
``N(s'; f(s, a), 0.09 I)``), every model of such a run weights transitions with a Gaussian pseudo-likelihood
``N(s'_k; f_hat(s, a)_k, sigma_k^2)`` per coordinate ``k``: the weights are then biased (the pseudo-likelihood is a
kernel that says how close a transition must be to a task's prediction to count as one of its transitions) but
finite.

The rule (``pseudo_likelihood_std="auto"``, the default):

- **Detection.** A run's dynamics are (near-)deterministic when an estimated Gaussian-noise model fits, on some
  coordinate, a noise std (marginal likelihood) below :data:`NEAR_DETERMINISTIC_RATIO` (1 %) of the standard
  deviation of that coordinate's one-step change ``s'_k - s_k`` on its training transitions, or when an exact model
  says it is deterministic (``transition_model.deterministic``, e.g. a ``mistransfer/*`` env with ``noise_std=0``;
  it must then have ``mean(obs, actions)``).
- **Scale.** ``sigma_k`` is the standard deviation of coordinate ``k``'s one-step change in the data of that first
  detection (the first estimated source model's training set, else the data an exact model is first evaluated on,
  else the target model's first training set): a transition within about one typical step of a task's prediction
  counts as one of its transitions. (The authors' 0.3 on cart-pole is of that size: the velocity changes there have
  a standard deviation of 0.2 to 0.35.) The scale is fixed then, and from then on every model of the run uses it:
  an exact deterministic model is ``N(mean(s, a), sigma^2)``, an estimated model uses ``max(fitted std, sigma_k)``
  on each coordinate, so that no model is narrower than the others because it happens to fit better (a narrower
  model wins every ratio by ``log`` of the width ratio at every step) and the ``log sigma`` terms cancel.
- A number (or one per observation coordinate) sets ``sigma`` instead; ``None`` turns the pseudo-likelihood off
  (estimated models keep their fitted noise; an exact deterministic model has no density and is refused).

One :class:`DeterministicDynamicsWarning` per run says what was detected and which scale is used.
"""

from collections.abc import Sequence
from typing import Any

import numpy as np

from sb3_mistransfer.common.user_warnings import warn_user

#: a fitted noise std below this fraction of the spread of a coordinate's change counts as (near-)deterministic
NEAR_DETERMINISTIC_RATIO = 0.01
#: under the pseudo-likelihood, a GP's regression noise std is at least this fraction of the scale (a smooth fit)
REGRESSION_NOISE_FLOOR = 0.01
#: a coordinate that never changes gets this scale relative to its magnitude (any positive scale then cancels)
_CONSTANT_RELATIVE_SCALE = 1e-6
_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)

PseudoLikelihoodStd = str | float | Sequence[float] | None


class DeterministicDynamicsWarning(UserWarning):
    """Transitions were found (near-)deterministic and are weighted with a Gaussian pseudo-likelihood."""


def check_pseudo_likelihood_std(value: Any) -> str | np.ndarray | None:
    """
    :param value: ``"auto"``, ``None``, a positive number or a list of positive numbers (one per coordinate)
    :return: ``"auto"``, ``None`` or the scales as a 1-D float array
    """
    if value is None or (isinstance(value, str) and value == "auto"):
        return value
    message = f"pseudo_likelihood_std must be 'auto', None, a positive number or a list of them, got {value!r}"
    if isinstance(value, str | bytes | bool):
        raise ValueError(message)
    try:
        scales = np.atleast_1d(np.asarray(value, dtype=np.float64))
    except (TypeError, ValueError):
        raise ValueError(message) from None
    if scales.ndim != 1 or scales.size == 0 or not np.all(np.isfinite(scales)) or np.any(scales <= 0):
        raise ValueError(message)
    return scales


def change_scale(obs: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
    """
    The automatic pseudo-likelihood scale: per coordinate, the standard deviation of the one-step change.

    :param obs: ``(n, obs_dim)`` states
    :param next_obs: ``(n, obs_dim)`` next states
    :return: ``(obs_dim,)`` positive scales (a coordinate that never changes gets a tiny one)
    """
    changes = np.asarray(next_obs, dtype=np.float64) - np.asarray(obs, dtype=np.float64)
    if changes.shape[0] == 0 or not np.all(np.isfinite(changes)):
        raise ValueError("cannot choose a pseudo-likelihood scale: no finite transitions")
    floor = _CONSTANT_RELATIVE_SCALE * np.maximum(1.0, np.abs(np.asarray(next_obs)).max(axis=0))
    return np.maximum(np.std(changes, axis=0), floor)


class PseudoLikelihood:
    """
    The run-level pseudo-likelihood setting shared by every model of a learner (see the module docstring).

    Shared, not copied: the likelihoods of all fitted models hold the same instance (``deepcopy`` returns it), so
    the scale chosen at the first detection is the scale of every model, and the warning is given once.

    :param std: ``"auto"``, ``None`` (off) or the scale (a number, or one per observation coordinate)
    :param obs_dim: flat observation dimension
    :param env_id: the target env id (for the warning)
    """

    def __init__(self, std: PseudoLikelihoodStd, obs_dim: int, env_id: str = "the target env") -> None:
        setting = check_pseudo_likelihood_std(std)
        self.obs_dim = int(obs_dim)
        self.env_id = env_id
        self.enabled = setting is not None
        self.automatic = isinstance(setting, str)
        self.scale: np.ndarray | None = None
        self._given: np.ndarray | None = None
        if isinstance(setting, np.ndarray):
            if setting.size not in (1, self.obs_dim):
                raise ValueError(
                    f"pseudo_likelihood_std has {setting.size} values but the observation has {self.obs_dim} coordinates"
                )
            self._given = np.broadcast_to(setting, (self.obs_dim,)).astype(np.float64)
        self.detected_by: str | None = None

    def restore(self, scale: np.ndarray) -> None:
        """
        Start active with a scale chosen earlier in the run (a rebuilt buffer, a loaded model): no new detection.

        :param scale: ``(obs_dim,)`` positive scales
        """
        scale = np.asarray(scale, dtype=np.float64).reshape(-1)
        if scale.shape != (self.obs_dim,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            raise ValueError(f"a pseudo-likelihood scale must be {self.obs_dim} positive numbers, got {scale}")
        self.scale = scale
        self.detected_by = "an earlier part of this run"

    def __deepcopy__(self, memo: dict[int, Any]) -> "PseudoLikelihood":
        return self  # one setting per run, shared by every (copied) likelihood

    @property
    def active(self) -> bool:
        """Whether this run's dynamics were found (near-)deterministic (every model then uses :attr:`scale`)."""
        return self.scale is not None

    def near_deterministic(self, fitted_std: np.ndarray, changes: np.ndarray) -> np.ndarray:
        """
        :param fitted_std: ``(k,)`` noise std fitted by a model
        :param changes: ``(n, k)`` one-step changes of the modelled coordinates on its training transitions
        :return: ``(k,)`` which coordinates look (near-)deterministic (all False when the option is off)
        """
        if not self.enabled:
            return np.zeros(np.shape(fitted_std), dtype=bool)
        return np.asarray(fitted_std) < NEAR_DETERMINISTIC_RATIO * np.std(changes, axis=0)

    def activate(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        what: str,
        coordinates: Sequence[int],
        fitted_std: np.ndarray | None = None,
    ) -> np.ndarray:
        """
        Mark the run's dynamics (near-)deterministic at its first detection, fix the scale and warn once.

        :param obs: ``(n, obs_dim)`` the detecting model's transitions (the scale is their change's spread)
        :param next_obs: ``(n, obs_dim)`` their next states
        :param what: the model, e.g. ``"the estimated target model"``
        :param coordinates: observation indices found deterministic
        :param fitted_std: the noise std the model had fitted on them (estimated models)
        :return: ``(obs_dim,)`` the run's scale
        """
        if self.scale is not None:
            return self.scale
        self.scale = self._given if self._given is not None else change_scale(obs, next_obs)
        self.detected_by = what
        coords = [int(c) for c in coordinates]
        found = (
            f"its fitted noise std {np.array2string(np.asarray(fitted_std), precision=3)} is under "
            f"{NEAR_DETERMINISTIC_RATIO:.0%} of the spread of the change"
            if fitted_std is not None
            else "its exact model is deterministic"
        )
        rule = "the standard deviation of each coordinate's one-step change" if self.automatic else "pseudo_likelihood_std"
        warn_user(
            f"{self.env_id}: the transitions are (near-)deterministic in observation coordinates {coords} for {what} "
            f"({found}). A density ratio of deterministic transitions is 0/0, so every model of this run weights "
            f"transitions with a Gaussian pseudo-likelihood N(s'; f(s, a), sigma^2), sigma = "
            f"{np.array2string(self.scale, precision=4)} ({rule}; estimated models use max(fitted std, sigma)): the "
            "importance weights are then finite but biased. Set pseudo_likelihood_std=<std, or one per observation "
            "coordinate> to choose the scale (wider: more transfer between tasks, more bias), or None to turn it off.",
            DeterministicDynamicsWarning,
        )
        return self.scale


class DeterministicModelDensity:
    """
    The pseudo-likelihood of an exact deterministic model: ``N(s'_k; mean(s, a)_k, sigma_k^2)`` on its coordinates
    (the others are a function of the state identical in every task, so they cancel), with the run's scale
    (:meth:`PseudoLikelihood.activate`: chosen on the first transitions this density is evaluated on when not set).

    :param model: an exact model with ``mean(obs, actions)`` (and ``sample``, used to simulate)
    :param pseudo_likelihood: the run's setting (enabled)
    :param coordinates: observation indices the density is over
    :param what: how the warning names this model
    """

    deterministic = False  # a density now

    def __init__(self, model: Any, pseudo_likelihood: PseudoLikelihood, coordinates: Sequence[int], what: str) -> None:
        if not callable(getattr(model, "mean", None)):
            raise ValueError(
                f"{what} ({type(model).__name__}) is deterministic but has no mean(obs, actions): a pseudo-likelihood "
                "needs the deterministic next state"
            )
        self.model = model
        self.pseudo_likelihood = pseudo_likelihood
        self.coordinates = np.asarray(coordinates, dtype=np.int64)
        self.what = what
        self._scales: np.ndarray | None = None

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64).reshape(len(obs), -1)
        next_obs = np.asarray(next_obs, dtype=np.float64).reshape(len(obs), -1)
        if self._scales is None:
            scale = self.pseudo_likelihood.activate(obs, next_obs, self.what, self.coordinates.tolist())
            self._scales = scale[self.coordinates]
        predicted = np.asarray(self.model.mean(obs, actions), dtype=np.float64)[:, self.coordinates]
        standardized = (next_obs[:, self.coordinates] - predicted) / self._scales
        return np.sum(-0.5 * standardized**2 - np.log(self._scales) - _LOG_SQRT_2PI, axis=1)

    def mean(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return self.model.mean(obs, actions)

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.model.sample(obs, actions, rng)

    def __repr__(self) -> str:
        return f"DeterministicModelDensity({self.model!r}, coordinates={self.coordinates.tolist()})"


def is_deterministic(model: Any) -> bool:
    """:return: whether an exact model declares deterministic transitions (``model.deterministic``)."""
    return bool(getattr(model, "deterministic", False))


def density_of(model: Any, pseudo_likelihood: PseudoLikelihood | None, what: str) -> Any:
    """
    The density a learner uses for an exact model: the model itself, or the run's pseudo-likelihood around its
    mean when it is deterministic.

    :param model: an exact transition model
    :param pseudo_likelihood: the run's setting (``None`` or disabled: a deterministic model is refused)
    :param what: how messages name the model (e.g. ``"the exact target model"``)
    :return: a model with a ``log_prob``
    """
    if not is_deterministic(model):
        return model
    if pseudo_likelihood is None or not pseudo_likelihood.enabled:
        raise ValueError(
            f"{what} ({model!r}) is deterministic: a Dirac transition has no density, so importance weights between "
            "tasks are undefined. Use pseudo_likelihood_std='auto' (the default) or a scale to weight its transitions "
            "with a Gaussian pseudo-likelihood, or give the task noise (noise_std > 0)"
        )
    coordinates = getattr(model, "stochastic_coordinates", None)
    if coordinates is None:
        coordinates = range(pseudo_likelihood.obs_dim)
    return DeterministicModelDensity(model, pseudo_likelihood, list(coordinates), what)


__all__ = [
    "NEAR_DETERMINISTIC_RATIO",
    "REGRESSION_NOISE_FLOOR",
    "DeterministicDynamicsWarning",
    "DeterministicModelDensity",
    "PseudoLikelihood",
    "PseudoLikelihoodStd",
    "change_scale",
    "check_pseudo_likelihood_std",
    "density_of",
    "is_deterministic",
]
