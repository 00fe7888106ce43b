"""jaxcrash: a differentiable, batched simulator of a vehicle frontal crash into a rigid barrier
with a four-stage energy absorption system built around a magnetorheological (MR) absorber.

SI units throughout (m, s, kg, N, J, V; speeds in m/s). Importing jaxcrash configures JAX
(`jaxcrash._runtime`): 64-bit mode (`JAXCRASH_X64=0` to opt out), one host device per CPU core
(`JAXCRASH_HOST_DEVICES=1` to opt out) and a persistent compilation cache in the user's cache
directory (`JAXCRASH_CACHE=0` to opt out).
"""

from . import _runtime

_runtime.configure_host_devices()  # before JAX starts its backends

import jax as _jax

_runtime.configure_precision(_jax)
_runtime.configure_compilation_cache(_jax)

from ._api import SimulationError as SimulationError
from ._api import crash_metrics as crash_metrics
from ._api import peaks as peaks
from ._api import peaks_and_crash_metrics as peaks_and_crash_metrics
from ._api import simulate as simulate
from ._control import FeedbackLaw as FeedbackLaw
from ._control import SemiActiveModel as SemiActiveModel
from ._control import VoltageSchedule as VoltageSchedule
from ._crash_metrics import CrashMetrics as CrashMetrics
from ._metrics import STATUS_MESSAGES as STATUS_MESSAGES
from ._metrics import Peaks as Peaks
from ._models import AbstractCrashModel as AbstractCrashModel
from ._models import BaseModel as BaseModel
from ._models import ProposedModel as ProposedModel
from ._params import AbsorberParams as AbsorberParams
from ._params import MRParams as MRParams
from ._params import VehicleParams as VehicleParams
from ._solve import SolverSettings as SolverSettings
from ._surrogates import smooth_max as smooth_max
from ._trajectory import Trajectory as Trajectory

__version__ = "0.1.0"


def __getattr__(name):
    # `PeakTracking` is a diffrax solver: importing it imports diffrax, which `import jaxcrash`
    # otherwise leaves until a solve is traced (see `jaxcrash._solve`).
    if name == "PeakTracking":
        from ._tracking import PeakTracking

        return PeakTracking
    if name == "StoredStepsAdjoint":  # a diffrax adjoint, likewise
        from ._adjoint import StoredStepsAdjoint

        return StoredStepsAdjoint
    raise AttributeError(f"module 'jaxcrash' has no attribute {name!r}")
