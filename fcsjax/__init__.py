"""fcsjax: a differentiable simulator of an active-active hydraulic flight control actuation system.

The rooms, each importing only from those above it in this list:

- :mod:`fcsjax.physics`: units, parameter trees, input signals, the blocks of the paper's Fig. 3-1
  (:mod:`fcsjax.physics.components`), the flight control computer's lanes and the assembled plant.
- :mod:`fcsjax.files`: file formats shared by every command (TOML reading, parameter files, the
  bench-schema CSV, writing outputs atomically, the compilation cache).
- :mod:`fcsjax.solve`: the stiff solver, the plant's driver, the sampled-data closed loop, the
  linearisation and the scipy reference.
- :mod:`fcsjax.analysis`, :mod:`fcsjax.scenario`, :mod:`fcsjax.paper`, :mod:`fcsjax.montecarlo` and
  the separate package ``identification``: what users run.
- :mod:`fcsjax.cli`: the command line, one module per command.

This module re-exports the names a user touches first.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from fcsjax.files.parameters import dumps as dumps_params, load as load_params, save as save_params  # noqa: E402
from fcsjax.physics.params import ParameterError, Params, get, replace  # noqa: E402
from fcsjax.physics.signals import NEVER, Chirp, Constant, Failures, Multisine, Sampled, Sequence, Sine, Step, Sum  # noqa: E402
from fcsjax.physics.system import ActiveActive, PlantInputs, Rig, RigInputs, RigParams  # noqa: E402
from fcsjax.solve.closed_loop import ClosedLoop, ClosedLoopInputs, simulate_closed_loop  # noqa: E402
from fcsjax.solve.linear import linearise  # noqa: E402
from fcsjax.solve.simulate import SolverConfig, Trajectory, equilibrium, simulate, solve_segment  # noqa: E402
from fcsjax.scenario import default_scenario, load_scenario  # noqa: E402

__version__ = "0.2.0"

__all__ = [
    "ActiveActive", "Chirp", "ClosedLoop", "ClosedLoopInputs", "Constant", "Failures", "Multisine", "NEVER",
    "ParameterError", "Params", "PlantInputs", "Rig", "RigInputs", "RigParams", "Sampled", "Sine", "SolverConfig",
    "Sequence", "Step", "Sum", "Trajectory", "__version__", "default_scenario", "dumps_params", "equilibrium", "get",
    "linearise", "load_params", "load_scenario", "replace", "save_params", "simulate", "simulate_closed_loop",
    "solve_segment",
]
