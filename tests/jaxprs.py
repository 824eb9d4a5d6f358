"""Reading traced programs in tests: the equations of a jaxpr, nested ones included."""

from __future__ import annotations

from collections.abc import Iterator

import jax.extend.core


def equations(jaxpr) -> Iterator:
    """Every equation of ``jaxpr`` and of the jaxprs nested in its equations (scan, cond, pjit bodies)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            yield from equations(sub)
