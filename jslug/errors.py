"""Errors a user meets at the edge of a run."""


class SceneError(ValueError):
    """A scene parameter is invalid; the message names it and the fix."""


def check_keys(what: str, given, known, extra=()) -> None:
    """Raise :class:`SceneError` for the first key of ``given`` not in ``known`` (or ``extra``),
    with the nearest valid keys (difflib) and the whole list.

    Args:
        what: the table's name in the message ('scene', 'solver', 'block', ...).
        given: the keys found.  known: the valid keys.  extra: further valid keys, listed first.
    """
    import difflib
    valid = list(extra) + sorted(k for k in known if k not in extra)
    for key in given:
        if key not in valid:
            lower = {}
            for k in valid:  # case-blind ('l0' finds 'L0'), each spelling kept
                lower.setdefault(k.lower(), []).append(k)
            near = [k for m in difflib.get_close_matches(str(key).lower(), list(lower), n=3, cutoff=0.6)
                    for k in lower[m]]
            hint = f" (did you mean {' or '.join(repr(k) for k in near)}?)" if near else ""
            raise SceneError(f"unknown {what} key {key!r}{hint}; known keys: {', '.join(valid)}")
