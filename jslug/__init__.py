"""jslug: a differentiable incompressible SPH solver for liquid slugs in pipes (JAX).

Korzilius, Tijsseling, Bozkus, Anthonissen, Schilders (2017),
"Modeling Liquid Slugs Accelerating in Inclined Conduits",
ASME J. Pressure Vessel Technol. 139(6).

Importing jslug enables JAX's float64 mode (``jax_enable_x64``): the solver
runs in float64 by default; a scene may ask for float32 (``solver.dtype``).
"""
import jax

from ._version import __version__  # noqa: F401

jax.config.update("jax_enable_x64", True)


from .scene import SOLVER_PRESETS, Block, Scene, SceneError, Solver, load_scene  # noqa: E402
from .simulate import Result, SimulationError, load, resume, simulate  # noqa: E402
from . import scenes  # noqa: E402
from . import holdup, oned  # noqa: E402
from . import gradients  # noqa: E402
from . import stability  # noqa: E402
from .sweep import SweepResult, load_sweep, sweep  # noqa: E402


__all__ = ["SOLVER_PRESETS", "Block", "Scene", "SceneError", "Solver", "load_scene", "scenes", "simulate", "Result",
           "SimulationError", "load", "resume", "oned", "holdup", "gradients", "stability", "sweep", "SweepResult", "load_sweep"]
