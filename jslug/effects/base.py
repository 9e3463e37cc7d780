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
        image_area: ``area(cfg, nl, x, ghosts) -> (G,)``, each wall image's area relative to its
            source's (folded into the image's kernel values and its Eq. 14 weight); ``ghosts``
            is the step's :class:`jslug.neighbors.GhostMap` of x.
        image_velocity: ``part(cfg, frame, prm) -> (N, 2)`` m/s, the part of v* that the
            wall images carry unmirrored (its normal part is the Neumann offset's).
        mirror_turn: ``turn(cfg, nl, ghosts, v, dt) -> (G, 2)``, the wall normal each image's
            first reflection uses for velocities in the compatible scheme's divergence (the
            wall's normal where the source ends the step, on a curved wall).
        after_correction: ``post(cfg, scheme, frame, x, v, prm, frozen) -> (x, v, records)``
            applied to the corrected positions and velocities (Eq. 8); ``records`` fills
            :class:`~jslug.step.StepInfo` fields.
        record: ``record(cfg, frame, p, v_new, parked, hybrid_state, prm) -> records``, per-step
            :class:`~jslug.step.StepInfo` fields (monitor pressures).
    """

    name: str
    summary: str
    validate: Callable | None = None
    body_force: Callable | None = None
    ghost_offset: Callable | None = None
    image_area: Callable | None = None
    image_velocity: Callable | None = None
    mirror_turn: Callable | None = None
    after_correction: Callable | None = None
    record: Callable | None = None
