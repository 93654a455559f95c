"""Checks of user-given settings shared by the learner and the data containers."""

from typing import Any

import numpy as np


def positive_int(name: str, value: Any, none_allowed: bool = False) -> int | None:
    """
    :param name: the setting's name, for the message
    :param value: an integer-valued number (``None`` too when ``none_allowed``)
    :return: the value as an int (or ``None``)
    :raises ValueError: for anything else, naming the setting
    """
    if value is None and none_allowed:
        return None
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float, np.integer, np.floating))
        or not np.isfinite(value)
        or value != int(value)
        or value < 1
    ):
        raise ValueError(f"{name} must be a positive integer{' or None' if none_allowed else ''}, got {value!r}")
    return int(value)


__all__ = ["positive_int"]
