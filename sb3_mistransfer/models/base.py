"""Target-model estimators and what they know of the target task (the transition-model protocol itself is in
:mod:`sb3_mistransfer.common.transitions`)."""

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces

from sb3_mistransfer.common.transitions import ActionInputs, SamplingModel, TerminalFn, TransitionModel
from sb3_mistransfer.models.pseudo_likelihood import PseudoLikelihood

if TYPE_CHECKING:
    from sb3_mistransfer.buffer import TrajectoryBuffer
    from sb3_mistransfer.common.distributions import PolicyDensity


#: ``() -> (density family, flat mean parameters)`` of the learner's current policy
PolicyGetter = Callable[[], tuple["PolicyDensity", np.ndarray]]
#: ``() -> {task key: (env id, task, transition model)}`` of the source tasks in the learner's data
SourceTasksGetter = Callable[[], dict[str, tuple[str, dict[str, Any], TransitionModel]]]


@dataclass(frozen=True)
class ModelContext:
    """
    What a model estimator may know about its learner's target task (given once, to :meth:`ModelEstimator.setup`).

    :param env_id: target env id
    :param task: target task parameters (env id + ``gym.make`` kwargs identity)
    :param observation_space: flat Box observation space
    :param action_space: Box action space (the dynamics see actions clipped to it) or Discrete one (actions are
        stored as indices)
    :param horizon: episode horizon T
    :param gamma: discount factor
    :param rng: the estimator's own random stream (simulations, sub-sampling); never shared with another consumer
    :param target_model: the target env's exact model when it has one -- for the ``"ideal"`` estimator only:
        estimators of an unknown model must never fit on it
    :param stochastic_coordinates: observation indices that carry the transition noise, as the env declares them
        (``None``: all); the other coordinates are a deterministic function, identical in every task, of the state
        and the stochastic coordinates, so they cancel in every density ratio and models give the density of the
        stochastic coordinates only (as the exact models of such envs do)
    :param transition_noise: the env family's noise form for estimated models (``None``: additive Gaussian)
    :param is_terminal: the env's vectorised termination test, used to end simulated episodes (``None``: they run
        for the whole horizon)
    :param policy: returns the learner's current policy (density family and parameters)
    :param source_tasks: returns the source tasks of the data the learner starts with and their (exact or
        estimated) models, in order of appearance; resolved on demand (e.g. discrete candidates ``"sources"``)
    :param pseudo_likelihood: the run's treatment of (near-)deterministic transitions, shared by all its models
        (``None``: off); see :mod:`sb3_mistransfer.models.pseudo_likelihood`
    """

    env_id: str
    task: Mapping[str, Any]
    observation_space: spaces.Box
    action_space: spaces.Box | spaces.Discrete
    horizon: int
    gamma: float
    rng: np.random.Generator
    target_model: TransitionModel | None = None
    stochastic_coordinates: tuple[int, ...] | None = None
    transition_noise: str | None = None
    is_terminal: TerminalFn | None = None
    policy: PolicyGetter | None = None
    source_tasks: SourceTasksGetter | None = None
    pseudo_likelihood: PseudoLikelihood | None = None

    @property
    def obs_dim(self) -> int:
        return int(np.prod(self.observation_space.shape))

    @property
    def action_dim(self) -> int:
        """Width of a stored action (1 for a ``Discrete`` index)."""
        return 1 if isinstance(self.action_space, spaces.Discrete) else int(np.prod(self.action_space.shape))

    @property
    def action_inputs(self) -> ActionInputs:
        """How a regression model sees a stored action (clipped, or one-hot)."""
        return ActionInputs(self.action_space)


class ModelEstimator(ABC):
    """
    Supplies the target task's transition log-density used in the importance weights.

    Life cycle: ``setup(context)`` once when the learner knows its target; ``log_prob`` must work from then on
    (before any target data it is the estimator's prior guess); ``update(buffer)`` after the sources are added and
    after every new target batch. When ``update`` returns True the buffer recomputes the target-task model column
    of its cache (and only that). ``fixed = True`` declares the model never changes (``update`` is not called).
    """

    fixed: bool = False

    def setup(self, context: ModelContext) -> None:
        """
        Called once when the learner knows its target.

        :param context: the target task, spaces, random stream and what the env declares about its dynamics
        """
        self.context = context
        self.observation_space = context.observation_space
        self.action_space = context.action_space

    def update(self, buffer: "TrajectoryBuffer") -> bool:
        """
        Refit on the buffer's data.

        :param buffer: all trajectories (sources and target batches); rows of task 0 are the target's
        :return: whether the model changed
        """
        return False

    @abstractmethod
    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        """Log-density of ``next_obs`` under the current estimate of the target model, ``(N,)``."""

    def diagnostics(self) -> dict[str, float]:
        """:return: scalars logged every iteration as ``train/model_<name>`` (e.g. the chosen candidate)."""
        return {}

    def config(self) -> dict[str, Any]:
        """:return: the estimator's constructor arguments (JSON-able where possible), for messages and checks."""
        return {}


__all__ = [
    "ModelContext",
    "ModelEstimator",
    "PolicyGetter",
    "SamplingModel",
    "SourceTasksGetter",
    "TerminalFn",
    "TransitionModel",
]
