"""Warnings that point at the user's line: the first caller outside this package and Stable-Baselines3."""

import os
import sys
import warnings

import stable_baselines3

import sb3_mistransfer

#: folders whose frames a warning skips (a call from ``MISGPOMDP(...)``, ``load``, ``learn`` goes through both)
_INTERNAL = tuple(os.path.dirname(os.path.abspath(m.__file__ or "")) + os.sep for m in (sb3_mistransfer, stable_baselines3))


def warn_user(message: str, category: type[Warning] = UserWarning) -> None:
    """
    ``warnings.warn`` attributed to the first frame outside ``sb3_mistransfer`` and ``stable_baselines3``, whatever
    path led here (so ``-W error`` and warning filters see the user's file and line, as with a hand-counted
    ``stacklevel`` that stays right when the code moves).

    :param message: the warning's text
    :param category: its class
    """
    frame = sys._getframe(1)
    level = 2  # warnings.warn's stacklevel of this function's caller
    while frame.f_back is not None and os.path.abspath(frame.f_code.co_filename).startswith(_INTERNAL):
        frame = frame.f_back
        level += 1
    warnings.warn(message, category, stacklevel=level)


__all__ = ["warn_user"]
