"""One ISPH time step, Eqs. (4)-(8), built once per scene (see :mod:`jslug.step.core`).

The step reads like the paper's list (:func:`make_step`):

0. neighbour list, rebuilt only when the Verlet skin is used up   (:mod:`.stages`);
1. kernel data, Gamma (9) and its regularised inverse            (:mod:`.pairs`);
   free surface (Marrone) and the Dirichlet rows                 (:mod:`.surface`);
2. auxiliary velocity v* = v^n + (body forces) dt                  (Eq. 4, Eq. 3);
3. pressure Poisson equation by PCG and its correction passes    (Eq. 5);
4. accelerations with the corrected gradient                      (Eq. 6);
5. v^{n+1} = v* + a dt                                             (Eq. 7);
6. x^{n+1} = x^n + (v^n + v^{n+1}) dt / 2                           (Eq. 8);
7. particle shifting (if declared), walls, checks and commit.
"""
from ..status import Status, describe_fault  # noqa: F401
from .core import TRACES, Begin, FullModel, default_model, make_step, warm_starts  # noqa: F401
from .monitors import inner_velocity, monitor_pressure  # noqa: F401
from .pairs import (PairData, compatible_pair_data, ghost_offset_values, ghost_offsets, mirror_table,  # noqa: F401
                    near_free_surface, pair_data, with_ghosts)
from .stages import COMPATIBLE_ISPH, CORRECTED_ISPH, PCG, SCHEMES, Frame, Scheme, scheme_for  # noqa: F401
from .surface import classify  # noqa: F401
from .types import (KNOWN_EFFECTS, ParticleSettings, Params, PressureSettings, State,  # noqa: F401
                    StepConfig, StepInfo, TimeSettings, with_values)
