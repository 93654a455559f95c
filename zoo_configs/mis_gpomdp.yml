# rl-zoo hyperparameters of MISGPOMDP with transfer from source tasks:
#   python -m sb3_mistransfer.train --algo mis_gpomdp --env <id>    (this file is the default config of --algo mis_gpomdp)
#
# Numbers: Tirinzoni, Salvini & Restelli (ICML 2019), Section 6, Table 1 and Appendix D. All runs: linear-Gaussian
# policies with sigma_pi^2 = 0.1 (LinearPolicy's default log_std_init), ideal (exact) transition models, gamma from
# the env (0.99, 0.99, 1.0). The paper re-samples the source tasks in every run: `seed: null` draws the tasks (and
# collects the data) with the run's --seed; a fixed integer pins them.
# Source datasets are built once per resolved spec and cached (see docs/zoo.md).
#
# The paper states its budgets only through the x-axes of its figures; n_timesteps below are of that order
# (episodes x horizon), tests and quick runs override them with -n.

# LQG transfer, Fig. 1 (left), Appendix D.1: PDCV (the best estimator there), SGD with step 1e-5, adaptive batches
# with n_min = 5 and ESS_min = 20, theta_0 = -0.1; 5 source tasks with A ~ U[0.6, 1.4] and B ~ U[0.8, 1.2],
# 8 behaviour policies theta in {-0.1, ..., -0.8}, 20 episodes per (task, policy) pair.
# Sample reuse (Fig. 1 right: no sources, fixed batch 10, SGD 8e-6):
#   -params sources:None adaptive_batch:False batch_episodes:10 learning_rate:8e-6
mistransfer/LQG1D-v0:
  n_timesteps: !!float 2e4  # 1000 target episodes of T = 20
  policy: LinearPolicy
  policy_kwargs:
    theta_init: [-0.1]
  estimator: PDCV
  model_estimator: ideal
  optimizer: sgd
  learning_rate: !!float 1e-5
  adaptive_batch: true
  n_min: 5
  ess_min: 20
  sources:
    sampler: {A: [0.6, 1.4], B: [0.8, 1.2]}
    n_tasks: 5
    seed: null
    policy_params: [[-0.1], [-0.2], [-0.3], [-0.4], [-0.5], [-0.6], [-0.7], [-0.8]]
    episodes_per_pair: 20

# Cart-pole, Fig. 2 (left), Appendix D.2: PD-MIS, SGD with step 1e-3, adaptive batches with n_min = 3 and
# ESS_min = 20, linear policy theta in R^4 without bias (theta_0 = 0); 5 source tasks with cart mass m ~ U[0.8, 1.2]
# and pole half-length l ~ U[0.3, 0.7], 10 episodes per (task, policy) pair, T = 200.
# The paper's behaviour policies are 10 GPOMDP iterates per source task. This config uses instead a fixed stand-in
# for such a learning curve: the gains k/10 * [0.1, 0.5, 3.0, 1.0] for k = 1..10 (on [x, x_dot, angle, angle_dot]),
# whose mean returns on the target task rise from ~40 (k = 1) through ~120 (k = 3) to 200 (k >= 7).
mistransfer/ContinuousCartPole-v0:
  n_timesteps: !!float 1e5  # ~500 target episodes at most (T = 200)
  policy: LinearPolicy
  estimator: PD-MIS
  model_estimator: ideal
  optimizer: sgd
  learning_rate: !!float 1e-3
  adaptive_batch: true
  n_min: 3
  ess_min: 20
  sources:
    sampler: {masscart: [0.8, 1.2], length: [0.3, 0.7]}
    n_tasks: 5
    seed: null
    policy_params:
      - [0.01, 0.05, 0.3, 0.1]
      - [0.02, 0.10, 0.6, 0.2]
      - [0.03, 0.15, 0.9, 0.3]
      - [0.04, 0.20, 1.2, 0.4]
      - [0.05, 0.25, 1.5, 0.5]
      - [0.06, 0.30, 1.8, 0.6]
      - [0.07, 0.35, 2.1, 0.7]
      - [0.08, 0.40, 2.4, 0.8]
      - [0.09, 0.45, 2.7, 0.9]
      - [0.10, 0.50, 3.0, 1.0]
    episodes_per_pair: 10

# Minigolf, Fig. 2 (right), Appendix D.3: PDCV, Adam with step 1e-2, adaptive batches with n_min = 5 and
# ESS_min = 20; polynomial features [1, s/20, (s/20)^2, (s/20)^3] (the authors' code; the paper text says
# [1, s, ..., s^4]), theta_0 = 0 (return ~ -20); 5 source tasks with putter length in [0.7, 1.0], friction in
# [0.065, 0.196] and hole diameter in [0.10, 0.15], 10 fixed behaviour policies, 40 episodes per pair, T = 20.
# The 10 policies are k/10 * theta_v (k = 1..10), theta_v the least-squares cubic fit of the hole-in-one speed
# sqrt(2 d x) of the target task (d = 5/7 * 0.131 * 9.81) on these features: "of increasing quality, from very
# conservative to overshooting" -- mean target returns -19, -19, -18, -15, -10, -6, -4.8, -4.6, -18, -27.
mistransfer/Minigolf-v0:
  n_timesteps: !!float 2e4  # >= 1000 target episodes (T = 20)
  policy: LinearPolicy
  policy_kwargs:
    features: polynomial
    degree: 3
    scale: 20.0
    bias: true
  estimator: PDCV
  model_estimator: ideal
  optimizer: adam
  learning_rate: !!float 1e-2
  adaptive_batch: true
  n_min: 5
  ess_min: 20
  sources:
    sampler: {putter_length: [0.7, 1.0], friction: [0.065, 0.196], hole_size: [0.10, 0.15]}
    n_tasks: 5
    seed: null
    policy_params:
      - [0.073, 1.180, -1.204, 0.567]
      - [0.147, 2.360, -2.409, 1.134]
      - [0.220, 3.540, -3.613, 1.701]
      - [0.294, 4.720, -4.818, 2.268]
      - [0.367, 5.900, -6.022, 2.835]
      - [0.440, 7.081, -7.226, 3.402]
      - [0.514, 8.261, -8.431, 3.969]
      - [0.587, 9.441, -9.635, 4.536]
      - [0.661, 10.621, -10.839, 5.103]
      - [0.734, 11.801, -12.044, 5.670]
    episodes_per_pair: 40

# Discrete cart-pole (not in the paper): the continuous cart-pole's noisy dynamics with a bang-bang force of
# +-10 N (Discrete(2)) and a categorical policy softmax(Theta s) (LinearPolicy on Discrete actions: 2 x 4
# parameters). PD-MIS as the continuous cart-pole, Adam 0.03 (the library default); 5 source tasks as there,
# behaviour policies whose logit difference is k/5 * [0.1, 0.5, 3.0, 1.0] . s (k = 1..5), 10 episodes per pair.
# An MLP policy: -params policy:MlpPolicy "policy_kwargs:dict(net_arch=[64, 64])" sources:None (behaviour
# networks are given as a saved dataset, sources: path/to/data.npz).
mistransfer/DiscreteCartPole-v0:
  n_timesteps: !!float 1e5
  policy: LinearPolicy
  estimator: PD-MIS
  model_estimator: ideal
  optimizer: adam
  learning_rate: 0.03
  adaptive_batch: true
  n_min: 3
  ess_min: 20
  sources:
    sampler: {masscart: [0.8, 1.2], length: [0.3, 0.7]}
    n_tasks: 5
    seed: null
    policy_params:
      - [0, 0, 0, 0, 0.02, 0.10, 0.6, 0.2]
      - [0, 0, 0, 0, 0.04, 0.20, 1.2, 0.4]
      - [0, 0, 0, 0, 0.06, 0.30, 1.8, 0.6]
      - [0, 0, 0, 0, 0.08, 0.40, 2.4, 0.8]
      - [0, 0, 0, 0, 0.10, 0.50, 3.0, 1.0]
    episodes_per_pair: 10
