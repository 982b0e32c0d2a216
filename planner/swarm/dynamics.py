"""The paper's kinematic vehicle model, vectorised: one source of truth.

    p' = v
    v' = -l (v - v_c)          l > 0 [1/s], per vehicle

``v_c`` is first limited to the vehicle's speed ``v_max`` [m/s]; an optional
``disturbance`` velocity ``w`` [m/s] (the wind of :mod:`columba.planner.swarm.field`) is
then added to it, so the vehicle tracks ``v_c + w`` (``v' = -l (v - v_c - w)``: it flies
``v_c`` relative to the air); an optional
acceleration limit ``a_max`` [m/s^2] clamps the change of velocity per step.  Without
the acceleration limit the step is the exact solution of the linear ODE over ``dt``
(so any ``dt`` is stable); with it, the velocity change is clipped to ``a_max * dt``
and the position integrates the mean velocity over the step.

Works in any dimension: the offline simulator uses (x, y) [m], the MAVLink simulator
(NED) [m].  Used by ``columba.planner.swarm.simulation`` and ``vehicle_sim``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def limit_norm(vectors: ArrayLike, limit: ArrayLike) -> FloatArray:
    """Scale each row of ``vectors`` so its Euclidean norm is at most ``limit``."""
    v = np.asarray(vectors, dtype=float)
    lim = np.asarray(limit, dtype=float)
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    lim = lim[..., None] if lim.ndim == v.ndim - 1 else lim
    scale = np.where(norm > lim, lim / np.maximum(norm, 1e-300), 1.0)
    return v * scale


def step(
    position: ArrayLike,
    velocity: ArrayLike,
    command: ArrayLike,
    gain_l: ArrayLike,
    v_max: ArrayLike,
    dt: float | ArrayLike,
    a_max: ArrayLike | None = None,
    disturbance: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Advance ``(N, d)`` positions [m] and velocities [m/s] by ``dt`` [s].

    ``dt`` is a scalar, or ``(N, 1)`` for a different step per vehicle.

    Args:
        command: velocity commands ``v_c`` [m/s; (N, d)].
        gain_l: velocity-tracking gain ``l`` [1/s]; scalar or (N,).
        v_max: speed limit [m/s]; scalar or (N,).  Applied to the command.
        a_max: optional acceleration limit [m/s^2]; scalar or (N,).
        disturbance: optional disturbance velocity ``w`` [m/s; (N, d) or (d,)], added to
            the limited command (wind: not limited by the vehicle's speed).

    Returns:
        New ``(position, velocity)``.
    """
    p = np.asarray(position, dtype=float)
    v = np.asarray(velocity, dtype=float)
    n = p.shape[0]
    l = np.broadcast_to(np.asarray(gain_l, dtype=float), (n,))[:, None]
    vmax = np.broadcast_to(np.asarray(v_max, dtype=float), (n,))
    vc = limit_norm(command, vmax)
    if disturbance is not None:
        vc = vc + np.asarray(disturbance, dtype=float)
    decay = np.exp(-l * dt)
    if a_max is None:
        v_new = vc + (v - vc) * decay
        p_new = p + vc * dt + (v - vc) * (1.0 - decay) / l
        return p_new, v_new
    amax = np.broadcast_to(np.asarray(a_max, dtype=float), (n,))
    dv = limit_norm((vc - v) * (1.0 - decay), amax * dt)
    v_new = v + dv
    p_new = p + 0.5 * (v + v_new) * dt
    return p_new, v_new


def filtered_position(position: ArrayLike, velocity: ArrayLike, gain_l: ArrayLike) -> FloatArray:
    """The paper's filtered position ``xi = p + v / l`` [m]; ``xi' = v_c``."""
    p = np.asarray(position, dtype=float)
    v = np.asarray(velocity, dtype=float)
    l = np.asarray(gain_l, dtype=float)
    if l.ndim == 1 and p.ndim == 2:
        l = l[:, None]
    return p + v / l
