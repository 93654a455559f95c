"""
rl-baselines3-zoo integration of MISGPOMDP.

- :mod:`sb3_mistransfer.zoo.sources`: the ``sources:`` hyperparameter (a dataset path or an inline spec that is
  built once and cached on disk). It does not import ``rl_zoo3``.
- :mod:`sb3_mistransfer.zoo.saved_data`: where a run keeps its trajectories (next to the model, or with a
  checkpoint). It does not import ``rl_zoo3``.
- :mod:`sb3_mistransfer.zoo.manager`: registration of the ``mis_gpomdp`` and ``gpomdp`` algorithms into
  ``rl_zoo3`` and the experiment manager that turns ``sources`` into a dataset. It imports ``rl_zoo3``, which
  patches gymnasium's ``TimeLimit`` for the whole process, so it is only imported by the command-line entry
  points ``python -m sb3_mistransfer.train`` and ``python -m sb3_mistransfer.enjoy``.

This package ``__init__`` imports neither, so ``import sb3_mistransfer.zoo.sources`` stays free of ``rl_zoo3``.
"""
