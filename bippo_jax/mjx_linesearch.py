"""MuJoCo-MJX's line search as a ``while_loop``: the same iterations, stopped once all are done.

mujoco-mjx 3.17's constraint solver (``mujoco.mjx._src.solver``) runs every line search
through ``_while_loop_scan(cond, body, x_0, max_iter)``: a ``lax.scan`` of
``max_iter = opt.ls_iterations`` steps, step k computing ``lax.cond(cond(x_k), body, identity)``,
a form written so that reverse-mode autodiff can pass through the solver. Under ``vmap`` (a
batch of environments) that ``cond`` becomes a select which computes ``body`` at every step,
so each solver iteration costs all ``opt.ls_iterations`` line-search iterations: 50, MuJoCo's
default, for Brax's Hopper, Walker2d, HalfCheetah, the two pendulums and Reacher (Brax sets 4
for Ant). On the CPU those iterations are serial work; on an H200 the 50-iteration scan
measured as fast as the while loop below at 64 envs (``experiments/results/mjx_linesearch_h200/``).

``while_loop_scan`` computes the same sequence,

    x_{k+1} = body(x_k)  while  cond(x_k) and k < max_iter,

as one ``lax.while_loop`` (``while_loop``) that ends when no environment of the batch is
still searching, wherever a search may take more than ``SCAN_UP_TO`` iterations (on Hopper
with random actions most searches end within 3 iterations, the longest within 25:
``experiments/results/mjx_linesearch_cpu/``). Environments that finished early keep their
value, as the scan's no-op branch keeps it, so the physics is the same computation: bit for
bit on the CPU under XLA's default flags for every Brax task measured, to a rounding of the
same operations where XLA generates other code (1 ulp of a velocity, the pendulum under the
test suite's flags; ``tests/test_mjx_linesearch.py``). Unlike MJX's form it cannot be
differentiated in reverse mode; nothing here differentiates through the physics.

``install()`` (called when ``bippo_jax.envs`` is imported) puts it in place of MJX's for every
program of the process, Brax's own trainer included when it runs in the same process.
``BIPPO_JAX_MJX_LINESEARCH=scan`` keeps MJX's.
"""

from __future__ import annotations

import contextlib
import inspect
import os

import jax

VARIABLE = "BIPPO_JAX_MJX_LINESEARCH"
CHOICES = ("while", "scan")


# Up to this many iterations MJX's scan stays: Brax's Ant allows 4 line-search iterations, and
# its env step took 8.0 ms as a while loop against 5.9 ms as MJX's scan (CPU, 64 envs,
# results/mjx_linesearch_cpu/), a short fixed loop being cheaper than a loop's test.
SCAN_UP_TO = 4


def while_loop_scan(cond_fun, body_fun, init_val, max_iter: int):
    """MJX's ``_while_loop_scan`` contract: ``body_fun`` applied while ``cond_fun`` holds, at
    most ``max_iter`` times; a ``while_loop`` past ``SCAN_UP_TO`` iterations, else MJX's scan."""
    if max_iter <= SCAN_UP_TO:
        return mjx_scan()(cond_fun, body_fun, init_val, max_iter)
    return while_loop(cond_fun, body_fun, init_val, max_iter)


def while_loop(cond_fun, body_fun, init_val, max_iter: int):
    """``body_fun`` applied while ``cond_fun`` holds, at most ``max_iter`` times, as one
    ``lax.while_loop`` (under ``vmap``: until no member's ``cond_fun`` holds)."""

    def cond(carry):
        value, count = carry
        return cond_fun(value) & (count < max_iter)

    def body(carry):
        value, count = carry
        return body_fun(value), count + 1

    return jax.lax.while_loop(cond, body, (init_val, 0))[0]


def choice() -> str:
    """The line search this process uses: ``BIPPO_JAX_MJX_LINESEARCH`` (default ``while``)."""
    value = os.environ.get(VARIABLE, "while")
    if value not in CHOICES:
        raise ValueError(f"{VARIABLE}={value!r}: expected one of {', '.join(CHOICES)}")
    return value


def install() -> str:
    """Put ``while_loop_scan`` in place of MJX's ``_while_loop_scan`` unless the variable says
    ``scan``; returns the line search in use. MJX's own is kept, with the reason returned, if
    its solver no longer has a function of that name and signature (another mujoco-mjx)."""
    from mujoco.mjx._src import solver

    if choice() == "scan":
        if hasattr(solver, "_mjx_while_loop_scan"):
            solver._while_loop_scan = solver._mjx_while_loop_scan
        return "scan"
    original = getattr(solver, "_mjx_while_loop_scan", getattr(solver, "_while_loop_scan", None))
    if original is None or list(inspect.signature(original).parameters) != [
        "cond_fun",
        "body_fun",
        "init_val",
        "max_iter",
    ]:
        return "scan (this mujoco-mjx has no _while_loop_scan(cond_fun, body_fun, init_val, max_iter))"
    solver._mjx_while_loop_scan = original
    solver._while_loop_scan = while_loop_scan
    return "while"


def in_use() -> str:
    """``while`` if MJX's line search is ours now, else ``scan``."""
    from mujoco.mjx._src import solver

    return "while" if solver._while_loop_scan is while_loop_scan else "scan"


def mjx_scan():
    """MJX's own ``_while_loop_scan`` (kept by ``install()``; before it, the one in place)."""
    from mujoco.mjx._src import solver

    return getattr(solver, "_mjx_while_loop_scan", solver._while_loop_scan)


@contextlib.contextmanager
def using(loop):
    """Programs traced inside run their line searches through ``loop`` (for comparisons:
    ``mjx_scan()``, ``while_loop_scan`` or an instrumented one); ``install()`` again after."""
    from mujoco.mjx._src import solver

    solver._while_loop_scan = loop
    try:
        yield
    finally:
        install()
