"""Lightning layer over torchekf: learn filter parameters from simulated or recorded data."""

from training.data import EKFDataModule
from training.module import EKFLearner

__all__ = ["EKFDataModule", "EKFLearner"]
