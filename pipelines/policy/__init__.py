"""The trained policy: the one reader of a train-apn run (:func:`load_policy`) and the front camera it trained with."""

from pipelines.policy.camera import FRONT, FrontCamera
from pipelines.policy.load import POLICY_NETWORK, Policy, dataset_inputs, load_policy

__all__ = ["FRONT", "FrontCamera", "POLICY_NETWORK", "Policy", "dataset_inputs", "load_policy"]
