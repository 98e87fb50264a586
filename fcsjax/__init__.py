"""fcsjax: a differentiable simulator of an active-active hydraulic flight control actuation system."""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import params as params, signals as signals, units as units  # noqa: E402
from .params import Params as Params, ParameterError as ParameterError, load as load_params  # noqa: E402
from .signals import NEVER as NEVER, Chirp as Chirp, Constant as Constant, Failures as Failures  # noqa: E402
from .signals import Sine as Sine, Step as Step, Sum as Sum  # noqa: E402
from .simulate import SolverConfig as SolverConfig, Trajectory as Trajectory  # noqa: E402
from .simulate import equilibrium as equilibrium, simulate as simulate, solve_segment as solve_segment  # noqa: E402
from .system import ActiveActive as ActiveActive, PlantInputs as PlantInputs, Rig as Rig  # noqa: E402
from .system import RigInputs as RigInputs, RigParams as RigParams  # noqa: E402
from .closed_loop import ClosedLoop as ClosedLoop, ClosedLoopInputs as ClosedLoopInputs  # noqa: E402
from .closed_loop import simulate_closed_loop as simulate_closed_loop  # noqa: E402
from .linear import linearise as linearise  # noqa: E402
