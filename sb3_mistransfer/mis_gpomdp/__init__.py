"""MISGPOMDP: policy gradient with transfer of trajectories by multiple importance sampling."""

from sb3_mistransfer.mis_gpomdp.mis_gpomdp import MISGPOMDP
from sb3_mistransfer.mis_gpomdp.policies import LinearPolicy

__all__ = ["MISGPOMDP", "LinearPolicy"]
