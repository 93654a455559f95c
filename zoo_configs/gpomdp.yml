# rl-zoo hyperparameters of the no-transfer baseline GPOMDP (MISGPOMDP with estimator GPOMDP: the last batch only,
# leave-one-out optimal baseline):
#   python -m sb3_mistransfer.train --algo gpomdp --env <id>    (this file is the default config of --algo gpomdp)
#
# Numbers: Tirinzoni, Salvini & Restelli (ICML 2019), Section 6, Table 1 and Appendix D: GPOMDP uses a fixed
# batch of 10 episodes in every experiment, with the same step size, optimizer, features and initial parameters as
# the transfer runs of mis_gpomdp.yml. sigma_pi^2 = 0.1 (the LinearPolicy default), gamma from the env.
# n_timesteps: the same budgets as mis_gpomdp.yml.

# LQG, Fig. 1 (left), Appendix D.1: SGD 1e-5, theta_0 = -0.1 (Fig. 1 right uses SGD 8e-6: -params learning_rate:8e-6).
mistransfer/LQG1D-v0:
  n_timesteps: !!float 2e4
  policy: LinearPolicy
  policy_kwargs: "dict(theta_init=[-0.1])"
  estimator: GPOMDP
  optimizer: sgd
  learning_rate: !!float 1e-5
  batch_episodes: 10

# Cart-pole, Fig. 2 (left), Appendix D.2: SGD 1e-3, linear policy in R^4 without bias, theta_0 = 0.
mistransfer/ContinuousCartPole-v0:
  n_timesteps: !!float 1e5
  policy: LinearPolicy
  estimator: GPOMDP
  optimizer: sgd
  learning_rate: !!float 1e-3
  batch_episodes: 10

# Minigolf, Fig. 2 (right), Appendix D.3: Adam 1e-2, features [1, s/20, (s/20)^2, (s/20)^3], theta_0 = 0.
# policy_kwargs as a string is the rl-zoo convention (evaluated by rl_zoo3); a mapping works too.
mistransfer/Minigolf-v0:
  n_timesteps: !!float 2e4
  policy: LinearPolicy
  policy_kwargs: "dict(features='polynomial', degree=3, scale=20.0, bias=True)"
  estimator: GPOMDP
  optimizer: adam
  learning_rate: !!float 1e-2
  batch_episodes: 10

mistransfer/DiscreteCartPole-v0:
  n_timesteps: !!float 1e5
  policy: LinearPolicy
  estimator: GPOMDP
  optimizer: adam
  learning_rate: 0.03
  batch_episodes: 10
