"""Motion and observation models (batched ``nn.Module``s with per-sample Jacobians)."""

from torchekf.frames import PLANAR_POSE, Mount, PlanarFrame, PoseFrame, SE3Frame, pose_frame
from torchekf.models.ackermann import Ackermann
from torchekf.models.base import (
    FunctionMotionModel,
    FunctionObservationModel,
    Model,
    MotionModel,
    ObservationModel,
)
from torchekf.models.camera import CameraSensor, PinholeDepthCamera, PinholeIntrinsics
from torchekf.models.diffdrive import DifferentialDrive
from torchekf.models.distortion import RadialPinholeCamera
from torchekf.models.encoders import EncoderDifferentialDrive
from torchekf.models.imu import IMU
from torchekf.models.landmark import LandmarkSensor
from torchekf.models.lidar import (
    PlanarRangeBearing,
    RangeAzimuthElevationLidar,
    RangeAzimuthLidar,
)
from torchekf.models.linear import ConstantVelocity, LinearMotion, LinearObservation
from torchekf.models.pose_dynamics import RigidBodyDynamics
from torchekf.models.pose_sensors import LandmarkPositionSensor, PositionSensor
from torchekf.models.quadrotor import QuadrotorDynamics
from torchekf.models.random_walk import RandomWalkStates
from torchekf.models.range_bearing import BearingSensor, RangeBearingSensor, RangeSensor
from torchekf.models.rigid_body import (
    PoseKinematics,
    QuaternionKinematics,
    RotationKinematics,
    SE3Odometry,
)
from torchekf.models.stereo import StereoCamera

__all__ = [
    "PLANAR_POSE",
    "Ackermann",
    "BearingSensor",
    "CameraSensor",
    "ConstantVelocity",
    "DifferentialDrive",
    "EncoderDifferentialDrive",
    "FunctionMotionModel",
    "FunctionObservationModel",
    "IMU",
    "LandmarkPositionSensor",
    "LandmarkSensor",
    "LinearMotion",
    "LinearObservation",
    "Model",
    "MotionModel",
    "Mount",
    "ObservationModel",
    "PinholeDepthCamera",
    "PinholeIntrinsics",
    "PlanarFrame",
    "PlanarRangeBearing",
    "PoseFrame",
    "PoseKinematics",
    "PositionSensor",
    "QuadrotorDynamics",
    "QuaternionKinematics",
    "RadialPinholeCamera",
    "RangeAzimuthElevationLidar",
    "RangeAzimuthLidar",
    "RandomWalkStates",
    "RangeBearingSensor",
    "RangeSensor",
    "RigidBodyDynamics",
    "RotationKinematics",
    "SE3Frame",
    "SE3Odometry",
    "StereoCamera",
    "pose_frame",
]
