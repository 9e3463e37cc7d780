"""Compiled when called from plain Python, inlined when traced.

JAX runs an un-jitted function operation by operation, and compiles each operation
for each new shape: the neighbour search or the free-surface classification called
from a notebook, a scene's validation or a test dispatches hundreds of operations,
each compiled once per shape (seconds in all). :func:`compiled_when_eager` gives such
a function one compiled program per shape instead. Inside a trace (a step, ``grad``,
``vmap``) the function is called as written, so a step's program is the same with or
without it.
"""
from __future__ import annotations

import functools

import jax


def compiled_when_eager(*static_argnums: int, static_argnames: tuple = ()):
    """Decorator: concrete arguments run ``jax.jit(fn, static_argnums=..., static_argnames=...)``
    (the static ones hashable: configurations, capacities, flags), traced ones ``fn``."""
    def deco(fn):
        jitted = jax.jit(fn, static_argnums=static_argnums, static_argnames=static_argnames)

        @functools.wraps(fn)
        def wrapper(*args, **kw):
            dynamic = ([a for i, a in enumerate(args) if i not in static_argnums],
                       {k: v for k, v in kw.items() if k not in static_argnames})
            if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(dynamic)):
                return fn(*args, **kw)
            return jitted(*args, **kw)
        return wrapper
    return deco
