"""Motion and observation models (batched ``nn.Module``s with per-sample Jacobians)."""

from torchekf.models.ackermann import Ackermann
from torchekf.models.base import (
    FunctionMotionModel,
    FunctionObservationModel,
    MotionModel,
    ObservationModel,
)
from torchekf.models.camera import PinholeDepthCamera, PinholeIntrinsics
from torchekf.models.diffdrive import DifferentialDrive
from torchekf.models.linear import ConstantVelocity, LinearMotion, LinearObservation

__all__ = [
    "Ackermann",
    "ConstantVelocity",
    "DifferentialDrive",
    "FunctionMotionModel",
    "FunctionObservationModel",
    "LinearMotion",
    "LinearObservation",
    "MotionModel",
    "ObservationModel",
    "PinholeDepthCamera",
    "PinholeIntrinsics",
]
