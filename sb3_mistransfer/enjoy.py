"""
Run a MISGPOMDP agent trained with the zoo: ``python -m sb3_mistransfer.enjoy --algo mis_gpomdp --env <id> -f logs``.

Every ``rl_zoo3.enjoy`` flag works (``--no-render``, ``-n``, ``--exp-id``, ``--load-best``, ``--deterministic``,
...); ``--device`` defaults to ``cpu``. See ``docs/zoo.md``. Needs the ``zoo`` extra (``rl_zoo3``).
"""

from collections.abc import Sequence


def main(argv: Sequence[str] | None = None) -> None:
    """
    :param argv: command-line arguments (default ``sys.argv[1:]``)
    """
    from sb3_mistransfer.zoo.manager import enjoy  # imports rl_zoo3 (which patches gymnasium's TimeLimit)

    enjoy(argv)


if __name__ == "__main__":
    main()
