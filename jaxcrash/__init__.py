"""jaxcrash: a differentiable, batched simulator of a vehicle frontal crash into a rigid barrier
with a four-stage energy absorption system built around a magnetorheological (MR) absorber.

SI units throughout (m, s, kg, N, J, V; speeds in m/s). Importing jaxcrash turns on JAX's 64-bit
mode (`jax_enable_x64`), because the model's peaks are only trustworthy in float64; set the
environment variable `JAXCRASH_X64=0` before importing to leave JAX's setting alone.
"""

import os as _os

import jax as _jax

if _os.environ.get("JAXCRASH_X64", "1") != "0":
    _jax.config.update("jax_enable_x64", True)

from ._api import SimulationError as SimulationError
from ._api import peaks as peaks
from ._api import simulate as simulate
from ._metrics import STATUS_MESSAGES as STATUS_MESSAGES
from ._metrics import Peaks as Peaks
from ._models import AbstractCrashModel as AbstractCrashModel
from ._models import BaseModel as BaseModel
from ._models import ProposedModel as ProposedModel
from ._params import AbsorberParams as AbsorberParams
from ._params import MRParams as MRParams
from ._params import VehicleParams as VehicleParams
from ._solve import SolverSettings as SolverSettings
from ._tracking import PeakTracking as PeakTracking
from ._trajectory import Trajectory as Trajectory

__version__ = "0.1.0"
