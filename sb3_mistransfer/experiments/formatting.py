"""Markdown formatting of the experiment tables: numbers at a few significant digits, means with their half-widths."""

import math
from collections.abc import Sequence

from sb3_mistransfer.experiments.results import mean_ci


def fmt(value: float, digits: int = 3) -> str:
    """``digits`` significant digits (exponent notation only for very small or large magnitudes)."""
    if not math.isfinite(value):
        return "n/a"
    if value != 0 and not 1e-3 <= abs(value) < 1e6:
        return f"{value:.{digits - 1}e}"
    return f"{value:.{max(digits - 1 - math.floor(math.log10(abs(value))), 0) if value else 0}f}"


def mean_pm(mean: float, half: float) -> str:
    """``mean ± half`` with the half-width at two significant digits and the mean at the same decimal place."""
    if half <= 0:
        return f"{fmt(mean)} ± 0"
    decimals = 1 - math.floor(math.log10(half))
    if decimals > 8:
        return f"{fmt(mean)} ± {fmt(half, 2)}"
    if decimals < 0:  # e.g. 1234 ± 150 -> 1230 ± 150
        return f"{round(mean, decimals):.0f} ± {round(half, decimals):.0f}"
    return f"{mean:.{decimals}f} ± {half:.{decimals}f}"


def cell(values: Sequence[float]) -> str:
    mean, half, n = mean_ci(values)
    if n == 0:
        return "n/a"
    if n == 1 or not math.isfinite(half):
        return fmt(mean)
    return mean_pm(mean, half)


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """:return: a markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


__all__ = ["cell", "fmt", "mean_pm", "table"]
