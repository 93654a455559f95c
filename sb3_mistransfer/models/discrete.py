"""
The ``"discrete"`` model estimator (paper Section 4.1): a posterior over a finite set of candidate target models,
and the candidate minimising the MSE bound of Theorem 4.1 as the target model of the importance weights.

Posterior (uniform prior unless given), in log space over every target transition seen so far (the policy terms
are the same for every candidate and cancel): ``log phi(f) = log phi_0(f) + sum log P_f(s' | s, a)``.

Bound of Theorem 4.1 divided by ``d B^2`` (``d``, ``B`` do not change the argmin), for a candidate ``f~``::

    (1/n) d_2(p(.|theta, f~) || q_alpha(.; f~))  +  8 alpha_tgt / alpha_0^2  sum_t E_{p_alpha}[ E_phi KL(P_f~ || P_f) ]

(the bias term before its Gaussian specialisation ``KL = ||f~ - f||^2 / (2 sigma^2)``, which gives the ``k_2`` of
Proposition 4.1, so it holds for any candidate family). Both expectations are taken under ``f~``, with ``n_sim``
simulated trajectories each: ``d_2 = E_{p(.|theta, f~)}[p / q_alpha]`` from trajectories of the current policy,
the KL from trajectories of the target mixture ``p_alpha`` (behaviour policies of the target batches in proportion
to their sizes) as the mean of ``log P_f~(s') - log P_f(s')`` over their simulated transitions. ``alpha_0`` is
the share of the current policy's own batch. Before any target data the bias term vanishes (``alpha_tgt = 0``)
and the variance term alone picks the candidate closest to the sources.
"""

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from scipy.special import logsumexp

from sb3_mistransfer.common.tasks import describe_task
from sb3_mistransfer.common.transitions import TransitionModel
from sb3_mistransfer.models.base import ModelContext, ModelEstimator
from sb3_mistransfer.models.pseudo_likelihood import density_of, is_deterministic
from sb3_mistransfer.models.simulation import (
    Behaviour,
    behaviour_prefix_log_density,
    initial_states,
    mixture_rows,
    model_log_likelihood,
    policy_prefix_log_densities,
    simulate,
)

if TYPE_CHECKING:
    from sb3_mistransfer.buffer import TrajectoryBuffer

#: ``candidates="sources"``: the source tasks of the learner's data (the paper's minigolf choice)
SOURCE_CANDIDATES = "sources"


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


class DiscreteModelEstimator(ModelEstimator):
    """
    Posterior over candidate target models; the weights use the candidate chosen by the bound of Theorem 4.1.

    :param candidates: task-parameter dicts of the target env (``gym.make`` kwargs; keys a candidate does not set
        keep the target env's value, e.g. ``noise_std``), :class:`TransitionModel` objects with ``log_prob`` and
        ``sample``, or ``"sources"`` for the source tasks' models
    :param prior: prior probabilities of the candidates (default uniform; normalised)
    :param n_sim: simulated trajectories per candidate and expectation of the bound (paper: 20 cart-pole, 50
        minigolf)
    """

    def __init__(
        self,
        candidates: Sequence[Mapping[str, Any] | TransitionModel] | str,
        prior: Sequence[float] | None = None,
        n_sim: int = 20,
    ) -> None:
        if isinstance(candidates, str):
            if candidates != SOURCE_CANDIDATES:
                raise ValueError(f"candidates must be a list of tasks / models or {SOURCE_CANDIDATES!r}, got {candidates!r}")
            if prior is not None:
                raise ValueError("prior cannot be given with candidates='sources' (their number is only known later)")
        elif isinstance(candidates, Mapping) or not isinstance(candidates, Sequence) or len(candidates) == 0:
            raise ValueError("candidates must be a non-empty list of task-parameter dicts or TransitionModel objects")
        else:
            for k, candidate in enumerate(candidates):
                if not isinstance(candidate, Mapping) and not callable(getattr(candidate, "log_prob", None)):
                    raise ValueError(
                        f"candidates[{k}] must be a dict of task parameters or a model with log_prob and sample, "
                        f"got {candidate!r}"
                    )
        self._spec = candidates
        self._prior = None if prior is None else self._check_prior(prior, len(candidates))
        self.n_sim = _positive_int("n_sim", n_sim)
        self.candidates: list[Mapping[str, Any] | TransitionModel] = [] if isinstance(candidates, str) else list(candidates)
        self.models: list[TransitionModel] = []
        self.labels: list[str] = []
        self.chosen = 0
        self.bound = np.zeros(0)
        self._log_likelihood = np.zeros(0)
        self._log_prior = np.zeros(0)
        self._processed: dict[int, Any] = {}

    @staticmethod
    def _check_prior(prior: Sequence[float], n: int) -> np.ndarray:
        values = np.asarray(prior, dtype=np.float64)
        if values.shape != (n,) or not np.all(np.isfinite(values)) or np.any(values <= 0):
            raise ValueError(f"prior must be {n} positive finite numbers (one per candidate), got {prior!r}")
        return values / values.sum()

    # -- candidates ---------------------------------------------------------------------------------------------

    def setup(self, context: ModelContext) -> None:
        super().setup(context)
        if isinstance(self._spec, str):
            self._candidates_from_sources(context)
            return
        models, labels = [], []
        for k, candidate in enumerate(self._spec):
            if isinstance(candidate, Mapping):
                model, label = self._task_model(context, k, candidate)
            else:
                model, label = candidate, f"{type(candidate).__name__} #{k}"
            self._check_model(context, k, label, model)
            models.append(density_of(model, context.pseudo_likelihood, f"discrete candidate {label}"))
            labels.append(label)
        self._set_candidates(models, labels, self._prior)

    @staticmethod
    def _task_model(context: ModelContext, k: int, candidate: Mapping[str, Any]) -> tuple[TransitionModel, str]:
        task = {**context.task, **candidate}
        label = describe_task(context.env_id, candidate)
        try:
            env = gym.make(context.env_id, **{key: v for key, v in task.items() if key != "max_episode_steps"})
        except Exception as error:  # gym.make raises many types for bad kwargs
            raise ValueError(f"candidates[{k}] {label}: cannot build the task ({type(error).__name__}: {error})") from error
        try:
            if env.observation_space.shape != context.observation_space.shape or (
                env.action_space.shape != context.action_space.shape
            ):
                raise ValueError(
                    f"candidates[{k}] {label}: spaces {env.observation_space.shape} / {env.action_space.shape} differ from "
                    f"the target's {context.observation_space.shape} / {context.action_space.shape}"
                )
            model = getattr(env.unwrapped, "transition_model", None)
        finally:
            env.close()
        if model is None:
            raise ValueError(f"candidates[{k}] {label}: the env exposes no exact transition_model to build the candidate")
        return model, label

    @staticmethod
    def _check_model(context: ModelContext, k: int, label: str, model: TransitionModel) -> None:
        if not callable(getattr(model, "sample", None)):
            raise ValueError(
                f"candidates[{k}] {label}: needs sample(obs, actions, rng) to simulate trajectories for the bound"
            )
        obs = np.zeros((2, context.obs_dim))
        actions = np.zeros((2, context.action_dim))
        try:
            next_obs = np.asarray(model.sample(obs, actions, context.rng), dtype=np.float64)  # type: ignore[attr-defined]
            if is_deterministic(model):  # no log_prob: its pseudo-likelihood needs the mean
                values = np.zeros(2) if np.shape(model.mean(obs, actions)) == obs.shape else np.zeros(0)  # type: ignore[attr-defined]
            else:
                values = np.asarray(model.log_prob(obs, actions, next_obs))
        except Exception as error:
            raise ValueError(
                f"candidates[{k}] {label}: does not accept observations of shape (N, {context.obs_dim}) and actions of "
                f"shape (N, {context.action_dim}) ({type(error).__name__}: {error})"
            ) from error
        if next_obs.shape != obs.shape or values.shape != (2,):
            raise ValueError(
                f"candidates[{k}] {label}: sample returned shape {next_obs.shape} and log_prob {values.shape}; expected "
                f"{obs.shape} and (2,) for the target's spaces"
            )

    def _set_candidates(self, models: list[TransitionModel], labels: list[str], prior: np.ndarray | None) -> None:
        self.models, self.labels = models, labels
        n = len(models)
        self._log_prior = np.log(np.full(n, 1.0 / n) if prior is None else prior)
        self._log_likelihood = np.zeros(n)
        self.chosen = int(np.argmax(self._log_prior))
        self.bound = np.full(n, np.nan)

    def _candidates_from_sources(self, context: ModelContext) -> None:
        tasks = context.source_tasks() if context.source_tasks is not None else {}
        if not tasks:
            raise ValueError(
                "model_estimator='discrete' with candidates='sources' needs source tasks in the data, and there are none"
            )
        models, labels = [], []
        self.candidates = []
        for k, (env_id, task, model) in enumerate(tasks.values()):
            label = describe_task(env_id, task)
            self._check_model(context, k, label, model)
            self.candidates.append(task)
            models.append(model)
            labels.append(label)
        self._set_candidates(models, labels, None)

    # -- posterior ----------------------------------------------------------------------------------------------

    @property
    def posterior(self) -> np.ndarray:
        """Posterior probabilities of the candidates given every target transition so far."""
        log_posterior = self._log_prior + self._log_likelihood
        if not np.any(np.isfinite(log_posterior)):
            return np.full(len(self.models), np.nan)
        return np.exp(log_posterior - logsumexp(log_posterior))

    @property
    def chosen_model(self) -> TransitionModel:
        return self.models[self.chosen]

    def _absorb_target_data(self, buffer: "TrajectoryBuffer") -> bool:
        new = [c for c in buffer.components if c.task_index == 0 and id(c) not in self._processed]
        for comp in new:
            obs, actions, next_obs = buffer.episodes.select(comp.rows).valid()
            for h, model in enumerate(self.models):
                values = np.asarray(model.log_prob(obs, actions, next_obs), dtype=np.float64)
                if np.any(np.isnan(values)):
                    raise ValueError(f"candidate {self.labels[h]} returned NaN log-densities on target transitions")
                self._log_likelihood[h] += float(values.sum())
            self._processed[id(comp)] = comp  # keeps the object alive, so its id is never reused
        if new and not np.any(np.isfinite(self._log_prior + self._log_likelihood)):
            raise ValueError(
                "every candidate of the discrete model estimator gives zero density to some target transition: none "
                f"can be the target's dynamics; candidates: {self.labels}"
            )
        return bool(new)

    # -- bound of Theorem 4.1 -----------------------------------------------------------------------------------

    def _current_behaviour(self, buffer: "TrajectoryBuffer") -> Behaviour:
        if self.context.policy is not None:
            family, params = self.context.policy()
            return Behaviour(family, np.asarray(params, dtype=np.float64))
        last = buffer.components[buffer.last_target_component()]
        return Behaviour(last.family, last.params)

    def bound_terms(self, buffer: "TrajectoryBuffer") -> tuple[np.ndarray, np.ndarray, float, float]:
        """
        Monte-Carlo terms of the bound for every candidate.

        :return: ``log d_2`` per candidate ``(H,)``, the expected-KL matrix ``KL[h, h']`` ``(H, H)`` (zeros without
            target data), ``alpha_tgt`` and ``alpha_0``
        """
        comps = buffer.components
        n = len(buffer)
        sizes = buffer.component_sizes.astype(np.float64)
        target = [j for j, c in enumerate(comps) if c.task_index == 0]
        current = self._current_behaviour(buffer)
        alpha_tgt = float(sizes[target].sum() / n) if target else 0.0
        last = comps[target[-1]] if target else None
        same_policy = last is not None and np.array_equal(last.params, current.params)
        alpha_0 = float(sizes[target[-1]] / n) if same_policy else 0.0
        behaviours = [current] + [Behaviour(comps[j].family, comps[j].params) for j in target]
        rng, r = self.context.rng, self.n_sim
        tasks = buffer.tasks
        task_of = np.array([c.task_index for c in comps])
        log_sizes = np.log(sizes)
        n_candidates = len(self.models)
        log_d2 = np.zeros(n_candidates)
        kl = np.zeros((n_candidates, n_candidates))
        for h, model in enumerate(self.models):
            rows = np.zeros(2 * r if target else r, dtype=np.int64)
            if target:
                rows[r:] = 1 + mixture_rows(sizes[target], r, rng)
            starts = initial_states(buffer, rows.shape[0], rng)
            rollouts = simulate(model.sample, starts, behaviours, rows, buffer.horizon, rng, self.context.is_terminal)  # type: ignore[attr-defined]
            own = rollouts.select(slice(0, r))
            policy_logs = policy_prefix_log_densities(own, comps)[:, -1, :]  # (r, M)
            model_logs = np.stack(
                [model_log_likelihood(own, model if k == 0 else task.model) for k, task in enumerate(tasks)], axis=1
            )
            if not np.all(np.isfinite(model_logs[:, 0])):
                raise ValueError(f"candidate {self.labels[h]} gives zero density to transitions it sampled itself")
            log_mixture = logsumexp(log_sizes + policy_logs + model_logs[:, task_of], axis=1) - np.log(n)
            log_current = behaviour_prefix_log_density(own, current)[:, -1] + model_logs[:, 0]
            log_d2[h] = float(logsumexp(log_current - log_mixture) - np.log(r))
            if target:
                mixture = rollouts.select(slice(r, 2 * r))
                own_ll = model_log_likelihood(mixture, model)
                for g, other in enumerate(self.models):
                    kl[h, g] = 0.0 if g == h else float(np.mean(own_ll - model_log_likelihood(mixture, other)))
        return log_d2, kl, alpha_tgt, alpha_0

    def _choose(self, buffer: "TrajectoryBuffer") -> int:
        log_d2, kl, alpha_tgt, alpha_0 = self.bound_terms(buffer)
        posterior = self.posterior
        # 0 * inf = 0: a candidate of posterior probability exactly 0 adds nothing to the expected KL.
        weighted = np.where(posterior[None, :] > 0, kl, 0.0) * np.nan_to_num(posterior, nan=0.0)[None, :]
        expected_kl = weighted.sum(axis=1)
        if alpha_tgt == 0.0:
            bound = log_d2  # the variance term alone, compared in log space (p / q_alpha is unbounded without a target batch)
        elif alpha_0 == 0.0:
            bound = expected_kl  # the bias coefficient is unbounded
        else:
            # With the current policy's own batch in the mixture, p / q_alpha <= 1 / alpha_0: d_2 cannot overflow.
            bound = np.exp(log_d2) / len(buffer) + 8.0 * alpha_tgt / alpha_0**2 * expected_kl
        if np.any(np.isnan(bound)):
            raise ValueError(
                f"the bound of Theorem 4.1 is undefined for candidates {np.flatnonzero(np.isnan(bound)).tolist()}"
            )
        self.bound = bound
        posterior = np.nan_to_num(posterior, nan=0.0)
        # A candidate that gives zero density to an observed target transition cannot be the target's model (and would
        # give those trajectories zero weight): choose among the candidates the data allow.
        possible = np.isfinite(self._log_prior + self._log_likelihood)
        allowed = possible if possible.any() else np.ones_like(possible)
        order = np.lexsort((-posterior, np.where(allowed, bound, np.inf), ~allowed))
        return int(order[0])

    # -- interface ----------------------------------------------------------------------------------------------

    def update(self, buffer: "TrajectoryBuffer") -> bool:
        self._absorb_target_data(buffer)
        if len(buffer) == 0:
            return False
        previous = self.chosen
        self.chosen = self._choose(buffer)
        return self.chosen != previous

    def log_prob(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        return np.asarray(self.models[self.chosen].log_prob(obs, actions, next_obs), dtype=np.float64)

    def sample(self, obs: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Draw next states from the chosen candidate."""
        return self.models[self.chosen].sample(obs, actions, rng)  # type: ignore[attr-defined]

    def diagnostics(self) -> dict[str, float]:
        posterior = self.posterior
        return {"chosen": float(self.chosen), "posterior_max": float(np.nanmax(posterior)) if posterior.size else float("nan")}

    def config(self) -> dict[str, Any]:
        candidates = (
            self._spec if isinstance(self._spec, str) else [dict(c) if isinstance(c, Mapping) else repr(c) for c in self._spec]
        )
        return {"candidates": candidates, "prior": None if self._prior is None else self._prior.tolist(), "n_sim": self.n_sim}


__all__ = ["SOURCE_CANDIDATES", "DiscreteModelEstimator"]
