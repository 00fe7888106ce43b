"""jaxcrash: a differentiable, batched simulator of a vehicle frontal crash into a rigid barrier
with a four-stage energy absorption system built around a magnetorheological (MR) absorber.

SI units throughout (m, s, kg, N, J, V; speeds in m/s). Importing jaxcrash configures JAX
(`jaxcrash._runtime`): 64-bit mode (`JAXCRASH_X64=0` to opt out), one host device per CPU core
(`JAXCRASH_HOST_DEVICES=1` to opt out) and a persistent compilation cache in the user's cache
directory (`JAXCRASH_CACHE=0` to opt out).
"""

from jaxcrash import _runtime

_runtime.configure_host_devices()  # before JAX starts its backends

import jax as _jax

_runtime.configure_precision(_jax)
_runtime.configure_compilation_cache(_jax)

from jaxcrash._engine.api import SimulationError as SimulationError
from jaxcrash._engine.api import crash_metrics as crash_metrics
from jaxcrash._engine.api import peaks as peaks
from jaxcrash._engine.api import peaks_and_crash_metrics as peaks_and_crash_metrics
from jaxcrash._engine.api import simulate as simulate
from jaxcrash._model.control import FeedbackLaw as FeedbackLaw
from jaxcrash._model.control import SemiActiveModel as SemiActiveModel
from jaxcrash._model.control import VoltageSchedule as VoltageSchedule
from jaxcrash._model.crash_metrics import CrashMetrics as CrashMetrics
from jaxcrash._model.outputs import STATUS_MESSAGES as STATUS_MESSAGES
from jaxcrash._model.outputs import Peaks as Peaks
from jaxcrash._model.models import AbstractCrashModel as AbstractCrashModel
from jaxcrash._model.models import BaseModel as BaseModel
from jaxcrash._model.models import ProposedModel as ProposedModel
from jaxcrash._model.params import AbsorberParams as AbsorberParams
from jaxcrash._model.params import MRParams as MRParams
from jaxcrash._model.params import VehicleParams as VehicleParams
from jaxcrash._engine.solve import SolverSettings as SolverSettings
from jaxcrash._model.surrogates import smooth_max as smooth_max
from jaxcrash._model.trajectory import Trajectory as Trajectory


def __getattr__(name):
    if name == "__version__":  # the installed distribution's (pyproject.toml), read on demand:
        from importlib.metadata import version  # its lookup is a noticeable part of an import

        return version("jaxcrash")
    # `PeakTracking` is a diffrax solver: importing it imports diffrax, which `import jaxcrash`
    # otherwise leaves until a solve is traced (see `jaxcrash._engine.solve`).
    if name == "PeakTracking":
        from jaxcrash._engine.tracking import PeakTracking

        return PeakTracking
    if name == "StoredStepsAdjoint":  # a diffrax adjoint, likewise
        from jaxcrash._engine.adjoint import StoredStepsAdjoint

        return StoredStepsAdjoint
    raise AttributeError(f"module 'jaxcrash' has no attribute {name!r}")
