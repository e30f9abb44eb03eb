"""The measurement stage: points, their location in the mesh, observation matrices, data.

Points are rows, shape (n, 3), in m, everywhere in the package's interfaces.
"""

from .dataset import MODALITIES, Dataset, add_noise, noise_variances
from .locate import gradient_observation_matrix, locate_points, observation_matrix
from .measurements import Measurements
from .observation import Observation, Rows

__all__ = ["MODALITIES", "Dataset", "Measurements", "Observation", "Rows", "add_noise",
           "gradient_observation_matrix", "locate_points", "noise_variances",
           "observation_matrix"]
