"""The registry of effects, in the order their body forces are summed.

A new effect is a module of this package with an :class:`~jslug.effects.base.Effect` and a
line here; the step fills its hooks from the declared effects when it is built, each
under the effect's name scope.
"""
from __future__ import annotations

from ..errors import SceneError
from . import bends, friction, gravity, hybrid, monitors, surface, viscosity
from .base import Effect

REGISTRY: dict = {e.name: e for e in (gravity.EFFECT, friction.EFFECT, surface.FREE_SURFACE, surface.SHIFTING,
                                       surface.DRIVE, viscosity.EFFECT, hybrid.EFFECT, bends.EFFECT,
                                       monitors.EFFECT)}
KNOWN_EFFECTS = tuple(REGISTRY)


def declared(cfg) -> tuple:
    """The declared effects of a step configuration, in registry order."""
    return tuple(e for name, e in REGISTRY.items() if cfg.has(name))


def hooks(cfg, kind: str) -> tuple:
    """((name, hook), ...) of the declared effects that fill the hook ``kind`` (a field of
    :class:`~jslug.effects.base.Effect`), in registry order."""
    return tuple((e.name, getattr(e, kind)) for e in declared(cfg) if getattr(e, kind) is not None)


def body_forces(cfg) -> tuple:
    """((name, force), ...) of the declared effects with a body force (Eq. 4)."""
    return hooks(cfg, "body_force")


def ghost_offsets(cfg) -> tuple:
    """((name, offset), ...) of the declared effects that add to the wall images' pressure."""
    return hooks(cfg, "ghost_offset")


def validate(scene) -> None:
    """Unknown effect names, then every effect's own checks (declared or not)."""
    effects = tuple(scene.effects)
    for e in effects:
        if e not in REGISTRY:
            raise SceneError(f"unknown effect {e!r} in effects; known effects: {', '.join(KNOWN_EFFECTS)}")
    for name, e in REGISTRY.items():
        if e.validate is not None:
            e.validate(scene, name in effects)


def describe() -> list:
    """(name, summary) of every known effect."""
    return [(e.name, e.summary) for e in REGISTRY.values()]


__all__ = ["Effect", "REGISTRY", "KNOWN_EFFECTS", "body_forces", "ghost_offsets", "hooks", "validate", "describe"]
