"""The starting point of a solve: `Guess` (a final time, and states / controls at given times),
a warm start from a `Solution`, or the default (boundary states interpolated linearly, zero
controls clipped into their bounds, the final time at the middle of its bounds), and the checks
of a guess a user passes."""

from __future__ import annotations

from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto._solution import Solution
from kdto._transcription import Transcription
from kdto.ocp import OCP, ResolvedOCP

__all__ = ["Guess"]


class Guess(eqx.Module):
    """An initial guess: the final time and states/controls at times `t` (linearly
    interpolated onto the collocation points).  With `t`, `x`, `u` left `None`, only the final
    time is given and the default guess (boundary states interpolated linearly, zero controls)
    is used with it."""

    T: object
    t: object = None
    x: object = None
    u: object = None


def _default_T(r: ResolvedOCP):
    finite_hi = jnp.isfinite(r.T_max)
    mid = 0.5 * (r.T_min + jnp.where(finite_hi, r.T_max, 0.0))
    return jnp.where(finite_hi, mid, jnp.maximum(r.T_min, 1.0))


def _initial_guess(ocp: OCP, r: ResolvedOCP, tr: Transcription, guess):
    """States (M, n), controls (M, m) and T for the collocation points."""
    tau = tr.point_tau()
    if guess is None or (isinstance(guess, Guess) and guess.t is None):
        if ocp.fixed_time:
            T = r.T_min
        else:
            T = _default_T(r) if guess is None else jnp.asarray(guess.T, r.x0.dtype)
        mid = jnp.where(
            jnp.isfinite(r.state_lo) & jnp.isfinite(r.state_hi),
            0.5
            * (
                jnp.where(jnp.isfinite(r.state_lo), r.state_lo, 0)
                + jnp.where(jnp.isfinite(r.state_hi), r.state_hi, 0)
            ),
            jnp.clip(0.0, r.state_lo, r.state_hi),
        )
        a = jnp.where(jnp.isnan(r.x0), jnp.where(jnp.isnan(r.xT), mid, r.xT), r.x0)
        b = jnp.where(jnp.isnan(r.xT), a, r.xT)
        # Free boundary components start inside their own bounds.
        a = jnp.where(jnp.isnan(r.x0), jnp.clip(a, r.x0_lo, r.x0_hi), a)
        b = jnp.where(jnp.isnan(r.xT), jnp.clip(b, r.xT_lo, r.xT_hi), b)
        X = a[None] + tau[:, None] * (b - a)[None]
        if ocp.layout is not None:
            # Decision parameters and the initial time start at their guesses (kdto._augment).
            X = ocp.layout.pad(X[:, : ocp.layout.num_states])
        U = jnp.broadcast_to(
            jnp.clip(0.0, r.control_lo, r.control_hi), (tr.num_points, ocp.num_controls)
        )
        return X, U, jnp.asarray(T, X.dtype)
    if isinstance(guess, Solution):
        T = jnp.asarray(r.T_min if ocp.fixed_time else guess.T, r.x0.dtype)
        X, U = guess.transcription.interpolate(guess.x, guess.u, guess.xdot, guess.T, tau * guess.T)
        return X, U, T
    T = jnp.asarray(r.T_min if ocp.fixed_time else guess.T, r.x0.dtype)
    tg = jnp.asarray(guess.t, r.x0.dtype)
    tq = tau * T
    xg, ug = jnp.asarray(guess.x, r.x0.dtype), jnp.asarray(guess.u, r.x0.dtype)
    X = jax.vmap(lambda col: jnp.interp(tq, tg * (T / tg[-1]), col), in_axes=1, out_axes=1)(xg)
    U = jax.vmap(lambda col: jnp.interp(tq, tg * (T / tg[-1]), col), in_axes=1, out_axes=1)(ug)
    return X, U, T


def _check_guess(ocp: OCP, guess):
    if guess is None or isinstance(guess, Solution):
        return guess
    if isinstance(guess, Mapping):
        guess = Guess(**{k: guess.get(k) for k in ("T", "t", "x", "u")})
    if not isinstance(guess, Guess):
        raise ValueError(
            "guess must be None, a Solution, a Guess or a mapping with keys T, t, x, u"
        )
    if guess.t is None:
        if guess.x is not None or guess.u is not None:
            raise ValueError("guess: give t, x and u together (or only T)")
        _check_guess_T(guess.T)
        return guess
    t, x, u = (np.asarray(v) for v in (guess.t, guess.x, guess.u))
    if t.ndim != 1 or x.shape != (t.size, ocp.num_states) or u.shape != (t.size, ocp.num_controls):
        raise ValueError(
            f"guess shapes must be t (K,), x (K, {ocp.num_states}), u (K, {ocp.num_controls}); "
            f"got {t.shape}, {x.shape}, {u.shape}"
        )
    for name, a in (("t", t), ("x", x), ("u", u)):
        if a.dtype.kind == "c":
            raise ValueError(f"guess.{name} must be real; got a complex array")
        if a.dtype.kind in "f" and not np.all(np.isfinite(a)):
            idx = np.argwhere(~np.isfinite(a))[0].tolist()
            raise ValueError(
                f"guess.{name} has a non-finite value ({a[tuple(idx)]} at index {idx})"
            )
    if np.any(np.diff(t) <= 0) or t[0] != 0:
        raise ValueError("guess.t must start at 0 and increase strictly")
    _check_guess_T(guess.T)
    return guess


def _check_batched_guess(guess, p_batch):
    if guess is None:
        raise ValueError("guess_batched=True needs a guess")
    b = jax.tree_util.tree_leaves(p_batch)[0].shape[0]
    leaves = jax.tree_util.tree_leaves(guess)
    bad = [np.shape(v) for v in leaves if np.ndim(v) == 0 or np.shape(v)[0] != b]
    if bad:
        raise ValueError(
            f"guess_batched=True: every leaf of guess needs the batch axis of size {b} first; "
            f"got shapes {bad}"
        )


def _check_guess_T(T):
    if np.ndim(T) != 0:
        raise ValueError(
            f"guess.T must be a scalar; got shape {np.shape(T)} (a guess with a batch axis "
            "needs solve_batch(..., guess_batched=True))"
        )
    # Traced values (a guess built inside the caller's jit) cannot be checked here.
    if not isinstance(T, jax.core.Tracer):
        a = np.asarray(T)
        if a.dtype.kind == "c":
            raise ValueError("guess.T must be real; got a complex value")
        if not (np.isfinite(a) and a > 0):
            raise ValueError(f"guess.T must be positive and finite; got {T}")
