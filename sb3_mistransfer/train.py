"""
Train MISGPOMDP with rl-baselines3-zoo: ``python -m sb3_mistransfer.train --algo mis_gpomdp --env <id> -conf <yml>``.

Every ``rl_zoo3.train`` flag works (``-n``, ``--seed``, ``-f``, ``--eval-freq``, ``--n-eval-envs``, ``-params``,
``--tensorboard-log``, ``--progress``, ``-i``, ...); the algorithms ``mis_gpomdp`` and ``gpomdp`` are registered
first and the ``mistransfer/*`` envs are imported. Without ``-conf``, the package's own ``zoo_configs/<algo>.yml``
is used (installed with the package). See ``docs/zoo.md``. Needs the ``zoo`` extra (``rl_zoo3``).
"""

import sys
from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> None:
    """
    Run the zoo's training; a bad ``sources`` entry exits with status 2 and a one-line message naming the key.

    :param argv: command-line arguments (default ``sys.argv[1:]``)
    """
    from sb3_mistransfer.zoo.manager import train  # imports rl_zoo3 (which patches gymnasium's TimeLimit)
    from sb3_mistransfer.zoo.sources import SourcesSpecError

    try:
        train(argv)
    except SourcesSpecError as error:
        print(f"sb3_mistransfer.train: error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
