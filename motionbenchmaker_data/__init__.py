"""MotionBenchMaker problems as typed Python objects."""

from .errors import CorruptedFileError, DataNotFoundError, InvalidDatasetError, MalformedFileError, MBMDataError
from .indices import parse_indices
from .install import install
from .problem import FINGER_NAMES, JOINT_NAMES, Box, Cylinder, MeshObstacle, Obstacle, Pose, Problem, Sphere
from .store import data_home, iter_problems, list_indices, list_sets, load_problem

__all__ = [
    "FINGER_NAMES",
    "JOINT_NAMES",
    "Box",
    "CorruptedFileError",
    "Cylinder",
    "DataNotFoundError",
    "InvalidDatasetError",
    "MBMDataError",
    "MalformedFileError",
    "MeshObstacle",
    "Obstacle",
    "Pose",
    "Problem",
    "Sphere",
    "data_home",
    "install",
    "iter_problems",
    "list_indices",
    "list_sets",
    "load_problem",
    "parse_indices",
]
