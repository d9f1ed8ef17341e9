"""Callbacks for Drake systems that do not keep their system alive forever.

Drake stores a Python LeafSystem's event and port callbacks in C++, where Python's garbage
collector cannot see them: a bound method there makes a reference cycle (system -> C++ ->
callback -> system) that is never collected, so every diagram built in a loop (a Monte Carlo
study builds one per run) would stay in memory (drake issues #23930, #24162). A callback made
by :func:`weak` reaches its system through a weak reference instead; the diagram keeps the
system alive, and both go when the diagram goes.
"""

from __future__ import annotations

import weakref

__all__ = ["weak"]


def weak(method):
    """``method`` (a bound method) as a plain function holding its object weakly."""
    ref = weakref.WeakMethod(method)
    name = getattr(method, "__name__", "callback")

    def call(*args):
        bound = ref()
        if bound is None:
            raise RuntimeError(f"the system of callback {name} no longer exists")
        return bound(*args)

    call.__name__ = name
    return call
