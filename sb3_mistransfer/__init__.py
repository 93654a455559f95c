"""sb3_mistransfer: transfer of trajectories between environments with different dynamics (MIS-GPOMDP) for SB3."""

import os

from sb3_mistransfer.dataset import Component, TrajectoryDataset, collect_dataset
from sb3_mistransfer.mis_gpomdp import MISGPOMDP, LinearPolicy

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = ["MISGPOMDP", "Component", "LinearPolicy", "TrajectoryDataset", "__version__", "collect_dataset"]
