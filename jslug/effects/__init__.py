"""Effects a scene declares, and how their code is marked in the compiled step.

A scene's ``effects`` (see :data:`jslug.step.KNOWN_EFFECTS`) choose, when the step
is built, which code is traced at all: an effect that is not declared leaves no
operation in the step. Every effect's code runs under a JAX name scope
``jslug.effect.<name>``, so that this can be checked on the traced program
(:func:`traced_effects`) and seen in a profiler.
"""
from __future__ import annotations

import functools

import jax

PREFIX = "jslug.effect."


def scope(effect: str):
    """Context manager: the operations traced inside belong to ``effect``."""
    return jax.named_scope(PREFIX + effect)


def scoped(effect: str):
    """Decorator: everything the function traces belongs to ``effect``."""
    def deco(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            with scope(effect):
                return fn(*args, **kwargs)
        return wrapper
    return deco


def sub_jaxprs(params):
    """The sub-programs (scan, while, cond, custom solves) among the parameters of an equation."""
    for value in params.values():
        for item in value if isinstance(value, (list, tuple)) else (value,):
            if hasattr(item, "eqns"):
                yield item
            elif hasattr(item, "jaxpr") and hasattr(item.jaxpr, "eqns"):
                yield item.jaxpr


def traced_effects(jaxpr) -> dict:
    """Effects whose code appears in a (closed) jaxpr: name -> number of operations.

    Walks every sub-program (scan, while, cond, custom solves) of ``jaxpr``, e.g.
    ``jax.make_jaxpr(step)(state, prm)``.
    """
    counts: dict = {}

    def walk(j):
        for eqn in j.eqns:
            stack = str(eqn.source_info.name_stack)
            for part in stack.split("/"):
                if part.startswith(PREFIX):
                    name = part[len(PREFIX):]
                    counts[name] = counts.get(name, 0) + 1
            for sub in sub_jaxprs(eqn.params):
                walk(sub)

    walk(jaxpr.jaxpr if hasattr(jaxpr, "jaxpr") else jaxpr)
    return counts
