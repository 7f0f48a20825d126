"""torchekf: learn the noise models and calibration of Extended Kalman Filters."""

__version__ = "0.1.0"
