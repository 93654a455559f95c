"""
Transfer on an environment without a known transition density: gymnasium's ``Pendulum-v1`` made stochastic.

:class:`NoisyPendulum` adds Gaussian noise to the angular velocity after every step (and moves the angle by the
same amount times ``dt``, as Pendulum's Euler step would), so the task is a genuine stochastic MDP whose density
nobody wrote down. Sources are collected at other gravities ``g``; the target task (``g = 10``) is learned with a
GP estimate of its dynamics and GP estimates of the source tasks' dynamics fitted from their own data::

    python -m sb3_mistransfer.examples.noisy_pendulum              # about a minute on two cores
    python -m sb3_mistransfer.examples.noisy_pendulum --iterations 5

Importing this module registers ``sb3_mistransfer/NoisyPendulum-v0`` (kwargs ``g``, ``noise_std``; 200 steps), so
``collect_dataset`` and ``MISGPOMDP`` can build the task from its id like any gymnasium env.
"""

import argparse
import time
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv

ENV_ID = "sb3_mistransfer/NoisyPendulum-v0"


class NoisyPendulum(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """
    Pendulum with Gaussian noise ``N(0, noise_std^2)`` on the angular velocity of every next state.

    Only the angular velocity (observation index 2) is random: given it, the next angle is
    ``theta + theta_dot' dt``, the same function of the state in every task, so the observation's ``cos``/``sin``
    are deterministic coordinates (``stochastic_coordinates = (2,)``). The velocity stays clipped to
    ``[-8, 8]`` as in Pendulum (a clipped value is an atom at the bound).

    :param env: a ``PendulumEnv`` (possibly wrapped)
    :param noise_std: std of the velocity noise (> 0)
    """

    #: observation indices that carry the transition noise (read by the model estimators)
    stochastic_coordinates = (2,)

    def __init__(self, env: gym.Env, noise_std: float = 0.05) -> None:
        super().__init__(env)
        if not isinstance(env.unwrapped, PendulumEnv):
            raise ValueError(f"NoisyPendulum wraps Pendulum-v1 envs, got {type(env.unwrapped).__name__}")
        if not np.isfinite(noise_std) or noise_std <= 0:
            raise ValueError(f"noise_std must be a positive number, got {noise_std!r}")
        self.noise_std = float(noise_std)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        _, reward, terminated, truncated, info = self.env.step(action)
        pendulum: PendulumEnv = self.env.unwrapped  # type: ignore[assignment]
        theta, theta_dot = pendulum.state
        noisy = float(
            np.clip(theta_dot + self.noise_std * self.np_random.standard_normal(), -pendulum.max_speed, pendulum.max_speed)
        )
        pendulum.state = np.array([theta + (noisy - theta_dot) * pendulum.dt, noisy])
        return pendulum._get_obs(), float(reward), terminated, truncated, info


def make_noisy_pendulum(g: float = 10.0, noise_std: float = 0.05, render_mode: str | None = None) -> gym.Env:
    """
    Entry point of ``sb3_mistransfer/NoisyPendulum-v0``.

    :param g: gravity (Pendulum's default 10)
    :param noise_std: std of the angular-velocity noise
    :param render_mode: Pendulum's render mode
    :return: the noisy pendulum
    """
    return NoisyPendulum(PendulumEnv(render_mode=render_mode, g=g), noise_std)


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=f"{__name__}:make_noisy_pendulum", max_episode_steps=200)

#: behaviour gains on the observation ``[cos theta, sin theta, theta_dot]`` of the source policies
SOURCE_GAINS = [[0.0, -2.0, -0.5], [0.0, -5.0, -1.0], [0.0, -8.0, -1.5]]
#: gravities of the source tasks (the target keeps Pendulum's g = 10)
SOURCE_GRAVITIES = (8.0, 12.0)


def main(argv: Sequence[str] | None = None) -> None:
    """:param argv: command-line arguments"""
    from sb3_mistransfer import MISGPOMDP, collect_dataset

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--iterations", type=int, default=30, help="gradient steps of each learner (default 30)")
    parser.add_argument("--episodes-per-pair", type=int, default=5, help="source episodes per (g, gain) pair (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sources and the learners (default 0)")
    args = parser.parse_args(argv)

    sources = collect_dataset(
        ENV_ID,
        tasks=[{"g": g} for g in SOURCE_GRAVITIES],
        policy_params=SOURCE_GAINS,
        episodes_per_pair=args.episodes_per_pair,
        seed=args.seed,
    )
    print(f"sources: {sources} at g = {list(SOURCE_GRAVITIES)}")
    target = gym.make(ENV_ID)  # g = 10
    try:
        MISGPOMDP("LinearPolicy", target, sources=sources)  # model_estimator="ideal" needs a density
    except ValueError as error:
        print(f"model_estimator='ideal' is refused:\n  {error}\n")

    settings: dict[str, Any] = {"optimizer": "adam", "learning_rate": 0.2, "n_min": 5, "ess_min": 20, "seed": args.seed}
    learners = {
        "PD-MIS, GP target + GP sources": MISGPOMDP(
            "LinearPolicy",
            gym.make(ENV_ID),
            sources=sources,
            estimator="PD-MIS",
            model_estimator="gp",
            source_models="estimated",
            **settings,
        ),
        "PD-MIS, sample reuse (no sources)": MISGPOMDP("LinearPolicy", gym.make(ENV_ID), estimator="PD-MIS", **settings),
    }
    print("| learner | target episodes | wall time (s) | mean return of the last 3 batches | learned gains |")
    print("|---|---|---|---|---|")
    for name, model in learners.items():
        start = time.perf_counter()
        episodes = []
        for _ in range(args.iterations):
            model.learn(total_timesteps=1, reset_num_timesteps=False)  # one iteration (a whole batch)
            episodes.append(model.batch_size_episodes)
        assert model.ep_info_buffer is not None
        returns = [info["r"] for info in list(model.ep_info_buffer)[-sum(episodes[-3:]) :]]
        print(
            f"| {name} | {sum(episodes)} | {time.perf_counter() - start:.1f} | {np.mean(returns):.1f} | "
            f"{np.round(model.get_policy_params(), 2).tolist()} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
