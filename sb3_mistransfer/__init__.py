"""sb3_mistransfer: transfer of trajectories between environments with different dynamics (MIS-GPOMDP) for SB3."""

import os

from sb3_mistransfer.common.own_envs import check_own_envs

check_own_envs()  # before any module of the package imports `envs` (a top-level name other projects use too)

from sb3_mistransfer.collection import collect_dataset  # noqa: E402  (after the check)
from sb3_mistransfer.dataset import Component, TrajectoryDataset  # noqa: E402
from sb3_mistransfer.mis_gpomdp import MISGPOMDP, LinearPolicy  # noqa: E402

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = ["MISGPOMDP", "Component", "LinearPolicy", "TrajectoryDataset", "__version__", "collect_dataset"]
