"""Errors a user meets at the edge of a run."""


class SceneError(ValueError):
    """A scene parameter is invalid; the message names it and the fix."""
