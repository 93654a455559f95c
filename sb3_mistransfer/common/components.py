"""
Component metadata and task identity: the leaf module that datasets, the buffer's storage and the mixture cache
share (it imports nothing of the package).
"""

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ORIGINS = ("source", "target")


def jsonable(value: Any, what: str) -> Any:
    try:
        return json.loads(json.dumps(value, allow_nan=False, default=_to_builtin))
    except (TypeError, ValueError) as error:
        raise ValueError(f"{what} must be JSON-serialisable with finite numbers: {error}") from error


def _to_builtin(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"object of type {type(value).__name__} is not JSON serialisable")


@dataclass(frozen=True)
class Component:
    """
    Metadata of one component: the behaviour policy and the task that generated its episodes.

    :param env_id: gymnasium id of the environment
    :param task: task parameters (``gym.make`` kwargs) of the episodes
    :param policy: behaviour policy class name (e.g. ``"LinearPolicy"``)
    :param policy_kwargs: its keyword arguments (density-relevant ones: features and std)
    :param policy_params: flat behaviour parameters theta_j
    :param origin: ``"source"`` (given data) or ``"target"`` (a batch collected by a learner in its target task)
    :param info: free JSON metadata (e.g. iteration, seed, horizon)
    """

    env_id: str
    task: dict[str, Any]
    policy: str
    policy_kwargs: dict[str, Any]
    policy_params: np.ndarray
    origin: str = "source"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.env_id, str) or not self.env_id:
            raise ValueError(f"component env_id must be a non-empty string, got {self.env_id!r}")
        if not isinstance(self.task, Mapping):
            raise ValueError(f"component task must be a dict of task parameters, got {self.task!r}")
        if self.origin not in ORIGINS:
            raise ValueError(f"component origin must be one of {ORIGINS}, got {self.origin!r}")
        if self.policy_params is None:
            raise ValueError("component has no behaviour policy parameters (policy_params is None)")
        params = np.asarray(self.policy_params, dtype=np.float64).reshape(-1)
        if params.size == 0 or not np.all(np.isfinite(params)):
            raise ValueError(f"behaviour policy parameters must be a non-empty finite vector, got {self.policy_params!r}")
        object.__setattr__(self, "policy_params", params)
        object.__setattr__(self, "task", jsonable(dict(self.task), "component task"))
        object.__setattr__(self, "policy_kwargs", jsonable(dict(self.policy_kwargs or {}), "component policy_kwargs"))
        object.__setattr__(self, "info", jsonable(dict(self.info), "component info"))

    @property
    def task_key(self) -> str:
        """Identity of the task (env id + parameters), used to match components with transition models."""
        return task_key(self.env_id, self.task)

    @property
    def params_summary(self) -> str:
        """The behaviour parameters for a message: all of a small vector, a digest of a network's."""
        params = self.policy_params
        if params.size <= 8:
            return str(params.tolist())
        return f"<{params.size} values, norm {float(np.linalg.norm(params)):.4g}, first {params[:3].tolist()}>"

    def to_json(self, with_params: bool = True) -> dict[str, Any]:
        """:param with_params: include the behaviour parameters as a JSON list (datasets store them as arrays)"""
        record = {
            "env_id": self.env_id,
            "task": self.task,
            "policy": self.policy,
            "policy_kwargs": self.policy_kwargs,
            "origin": self.origin,
            "info": self.info,
        }
        return record | {"policy_params": self.policy_params.tolist()} if with_params else record

    @classmethod
    def from_json(cls, data: Mapping[str, Any], policy_params: np.ndarray | None = None) -> "Component":
        """:param policy_params: the behaviour parameters when the record does not hold them (format 2)"""
        required = {"env_id", "task", "policy"} | ({"policy_params"} if policy_params is None else set())
        missing = required - set(data)
        if missing:
            raise ValueError(f"component metadata lacks {sorted(missing)}")
        return cls(
            env_id=data["env_id"],
            task=data["task"],
            policy=data["policy"],
            policy_kwargs=data.get("policy_kwargs", {}),
            policy_params=np.asarray(data["policy_params"] if policy_params is None else policy_params, dtype=np.float64),
            origin=data.get("origin", "source"),
            info=data.get("info", {}),
        )


def task_key(env_id: str, task: Mapping[str, Any]) -> str:
    """Canonical string of (env id, task parameters); two components share dynamics iff their keys are equal."""
    return json.dumps({"env_id": env_id, "task": jsonable(dict(task), "task")}, sort_keys=True)


__all__ = ["ORIGINS", "Component", "jsonable", "task_key"]
