"""What an effect is: a name, its checks on a scene, and the hooks of the step it fills."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Effect:
    """One effect a scene may declare.

    Args:
        name: the name a scene declares (and the name scope ``jslug.effect.<name>`` its
            code is traced under).
        summary: one line for the documentation.
        validate: ``validate(scene, declared)`` raises :class:`jslug.SceneError` naming the
            parameter and the fix; called for every known effect, declared or not (a scene
            that sets P without 'drive' is caught by 'drive').
        body_force: ``force(cfg, frame, prm, model) -> (N, 2)`` m/s^2, summed into Eq. (4).
        ghost_offset: ``offset(cfg, nl, x, pair_data, prm, v, src) -> (G,)`` Pa or None, added
            to each wall image's pressure (the Neumann condition at the walls).
    """

    name: str
    summary: str
    validate: Callable | None = None
    body_force: Callable | None = None
    ghost_offset: Callable | None = None
