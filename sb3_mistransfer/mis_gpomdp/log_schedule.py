"""When ``MISGPOMDP.learn()`` writes its log tables: iterations are a few episodes, far smaller than PPO's rollouts."""

from typing import Literal

#: log tables written per ``learn()`` call with ``log_interval="auto"``
AUTO_LOG_TABLES = 25

LogInterval = int | Literal["auto"] | None


class LogSchedule:
    """
    Decides after each iteration whether to write the log table.

    ``"auto"`` writes :data:`AUTO_LOG_TABLES` tables per call, evenly spaced in env steps, and always one after the
    last iteration; an int ``k`` writes every ``k`` iterations (as SB3); ``None`` never.

    :param log_interval: ``"auto"``, a positive int or None
    :param start_timesteps: env steps done when the call started
    :param total_timesteps: env steps at which the call ends
    """

    def __init__(self, log_interval: LogInterval, start_timesteps: int, total_timesteps: int) -> None:
        valid_int = isinstance(log_interval, int) and not isinstance(log_interval, bool) and log_interval >= 1
        if not (log_interval is None or log_interval == "auto" or valid_int):
            raise ValueError(f"log_interval must be 'auto', a positive int or None, got {log_interval!r}")
        self.log_interval = log_interval
        self.start_timesteps = start_timesteps
        self.total_timesteps = total_timesteps
        self._tables = 0

    def due(self, iteration: int, num_timesteps: int) -> bool:
        """
        :param iteration: iterations done in this call (1 after the first)
        :param num_timesteps: env steps done so far
        :return: whether to write the log table now
        """
        if self.log_interval is None:
            return False
        if self.log_interval != "auto":
            return iteration % self.log_interval == 0
        if num_timesteps >= self.total_timesteps:
            reached = AUTO_LOG_TABLES
        else:
            done = (num_timesteps - self.start_timesteps) / max(self.total_timesteps - self.start_timesteps, 1)
            reached = int(AUTO_LOG_TABLES * done)
        if reached > self._tables:
            self._tables = reached
            return True
        return False
