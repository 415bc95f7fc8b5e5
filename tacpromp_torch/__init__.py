"""tacpromp_torch: Tactile Probabilistic Movement Primitives in PyTorch.

Infer the whole motion of a robot arm and hand from the tactile response that a grasp should
produce (Dave & Rueckert, "Predicting full-arm grasping motions from anticipated tactile
responses"). Equation numbers in docstrings refer to that paper.
"""
from .data import DemoDataset, Demonstration, load_dataset, save_dataset
from .layout import DEFAULT_LAYOUT, DEFAULT_NOISE, ChannelLayout
from .metrics import atre, orientation_error, robot_rmse
from .mixture import ExtrapolationWarning, TacProMPMixture
from .posterior import TrajectoryPosterior
from .promp import TacProMP
from .selection import loocv_rmse

__all__ = ["TacProMP", "TacProMPMixture", "TrajectoryPosterior", "ChannelLayout",
           "DEFAULT_LAYOUT", "DEFAULT_NOISE", "loocv_rmse", "atre", "robot_rmse",
           "orientation_error", "ExtrapolationWarning", "Demonstration", "DemoDataset",
           "load_dataset", "save_dataset"]
__version__ = "0.1.0"
