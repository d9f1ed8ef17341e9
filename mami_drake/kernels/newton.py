"""The closure's damped Newton iteration, written once for every mechanism and both paths.

:func:`damped_newton` is a template: its three problem functions are globals bound per use,

``RESIDUAL(F, I, phi, y) -> (err, r, aux)``
    the loop-closure residual r at the configuration y, its size err (max |r_i|, NaN when any
    entry is), and whatever ``DIRECTION`` reuses (e.g. the legs' link vectors);
``DIRECTION(F, I, phi, y, r, aux) -> (step, ok)``
    the Newton step (J^-1 r over the solved coordinates); ok False when J is singular;
``RETRACT(F, I, y, t, step) -> y'``
    y moved by -t step;

with ``F``, ``I`` the problem's data (the kernels' packed mechanism, or any object on the
Python path). :func:`compiled_newton` makes a compiled copy (numba, cached under the problem's
name), :func:`python_newton` a plain Python one: the parallel mechanism's Python kinematics
and the compiled kernel both run this text.

The iteration: from y0, while err > tol, a Newton step damped by backtracking (halve t until
the residual decreases, down to t < 1e-4), which keeps Newton from jumping to another
assembly mode; a step that no longer decreases the residual ends the iteration when the
residual is within 10 tol (converged to rounding), and fails ("stalled") otherwise.
"""

from __future__ import annotations

import types

from mami_drake.kernels.jit import (
    CLOSURE_NO_CONVERGENCE,
    CLOSURE_SINGULAR,
    CLOSURE_STALLED,
    NON_FINITE,
    OK,
    specialize,
)

__all__ = ["damped_newton", "compiled_newton", "python_newton", "vector_retract"]


def damped_newton(F, I, phi, y0, tol, max_iterations):
    """(status, y, r, aux, iterations) of the damped Newton iteration from y0 (the template)."""
    y = y0
    err, r, aux = RESIDUAL(F, I, phi, y)  # noqa: F821 - bound per problem
    if err != err:
        return NON_FINITE, y, r, aux, 0
    it = 0
    while err > tol:
        if it >= max_iterations:
            return CLOSURE_NO_CONVERGENCE, y, r, aux, it
        step, ok = DIRECTION(F, I, phi, y, r, aux)  # noqa: F821
        if not ok:
            return CLOSURE_SINGULAR, y, r, aux, it
        t = 1.0
        while True:
            y_new = RETRACT(F, I, y, t, step)  # noqa: F821
            err_new, r_new, aux_new = RESIDUAL(F, I, phi, y_new)  # noqa: F821
            if err_new < err or t < 1e-4:
                break
            t *= 0.5
        it += 1
        if not err_new < err:
            if err_new <= 10 * tol:
                y, r, aux, err = y_new, r_new, aux_new, err_new
                break
            return CLOSURE_STALLED, y, r, aux, it
        y, r, aux, err = y_new, r_new, aux_new, err_new
    return OK, y, r, aux, it


def vector_retract(F, I, y, t, step):
    """y - t step (every coordinate solved)."""
    return y - t * step


def compiled_newton(name: str, residual, direction, retract, inline: bool = False):
    """:func:`damped_newton` compiled with the given (compiled) problem functions (``inline``:
    inlined into its compiled callers)."""
    return specialize(damped_newton, name, inline, RESIDUAL=residual, DIRECTION=direction, RETRACT=retract)


def python_newton(residual, direction, retract):
    """:func:`damped_newton` as plain Python with the given (Python) problem functions."""
    g = dict(damped_newton.__globals__)
    g.update(RESIDUAL=residual, DIRECTION=direction, RETRACT=retract)
    return types.FunctionType(damped_newton.__code__, g, "damped_newton", damped_newton.__defaults__)
