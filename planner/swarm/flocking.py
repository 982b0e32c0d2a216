"""The optimized flocking baseline of Vasarhelyi et al. (Science Robotics 2018).

The paper compares its controller with this one.  Terms, per agent ``i`` at position
``p_i`` [m] with velocity ``v_i`` [m/s] (their eq. 1-9; the tube plays the arena):

* repulsion, ``r_ij < r0_rep``:  ``p_rep (r0_rep - r_ij) (p_i - p_j) / r_ij``
* velocity alignment with friction: with the braking curve
  ``D(r, a, p) = 0 (r <= 0); r p (0 < r p < a / p); sqrt(2 a r - a^2 / p^2) otherwise``
  and ``v_fmax = max(v_frict, D(r_ij - r0_frict, a_frict, p_frict))``, if
  ``|v_j - v_i| > v_fmax``:  ``C_frict (|v_ij| - v_fmax) (v_j - v_i) / |v_ij|``
* wall avoidance with shill agents: on each tube wall (the nearest boundary point on
  each side) a virtual agent moves at ``v_shill`` along the inward normal; with
  ``v_smax = D(r_is - r0_shill, a_shill, p_shill)``, if ``|v_s - v_i| > v_smax``:
  ``C_shill (|v_s - v_i| - v_smax) (v_s - v_i) / |v_s - v_i|``
* self-propulsion / migration: ``v_flock`` along the tube tangent at ``p_i`` (0 past the
  finishing line, where the walls end too -- or, as for the pigeon controller, after a
  run-out of ``exit_distance_m`` beyond it; the simulator gives both the same).

The sum is cut to ``v_max`` keeping its direction (their eq. 9).  The defaults
(:data:`FLOCKING_DEFAULTS`) are scaled from the paper's optimised set (metre-scale drones
~10 m apart) down to vehicles of radius 0.25 m in tubes a few metres wide; they are the
baseline's, not tuned to beat it.  A tuned set -- found as Vasarhelyi et al. found
theirs, by an evolutionary search for speed under a hard safety constraint
(``benchmarks/flocking_tune.py``) -- is data, ``configs/flocking_tuned.toml``
(:func:`tuned_params`); nothing here changes unless a caller asks for it.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from columba.planner.swarm.dynamics import limit_norm
from columba.planner.tube import Tube

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FlockingParams:
    v_flock: float = 3.0  # preferred migration speed [m/s]
    v_max: float = 3.0  # speed limit [m/s]
    r0_rep: float = 0.8  # repulsion range [m]
    p_rep: float = 2.0  # repulsion gain [1/s]
    r0_frict: float = 1.2  # friction stopping-point offset [m]
    c_frict: float = 0.1  # friction coefficient [-]
    v_frict: float = 0.3  # velocity slack of friction [m/s]
    p_frict: float = 3.0  # friction braking gain [1/s]
    a_frict: float = 2.0  # friction braking acceleration [m/s^2]
    r0_shill: float = 0.3  # shill stopping-point offset from the wall [m]
    v_shill: float = 2.0  # shill agent speed (inward) [m/s]
    p_shill: float = 3.0  # shill braking gain [1/s]
    a_shill: float = 3.0  # shill braking acceleration [m/s^2]
    c_shill: float = 1.0  # shill coefficient [-]
    exit_distance_m: float = 0.0  # migration continues this far past the finishing line [m]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"flocking.{f.name} must be a non-negative number, got {value!r}")
        for name in ("v_max", "p_frict", "p_shill", "a_frict", "a_shill"):
            if getattr(self, name) <= 0:
                raise ValueError(f"flocking.{name} must be positive, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], base: "FlockingParams | None" = None) -> "FlockingParams":
        """``base`` (default :data:`FLOCKING_DEFAULTS`) with ``values`` replaced; an
        unknown name is a ValueError naming it."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"flocking.{unknown[0]}: unknown parameter (known: {', '.join(sorted(names))})")
        return dataclasses.replace(base or FLOCKING_DEFAULTS, **{k: float(v) for k, v in values.items()})


FLOCKING_DEFAULTS = FlockingParams()

TUNED_FILE = "flocking_tuned.toml"


def tuned_file() -> Path:
    """Where the tuned set is: the installed ``columba.configs`` data, else the repo's ``configs/``."""
    try:
        from importlib.resources import files

        probe = files("columba.configs") / TUNED_FILE
        if probe.is_file():
            return Path(str(probe))
    except (ModuleNotFoundError, TypeError, NotADirectoryError):
        pass
    return Path(__file__).resolve().parents[2] / "configs" / TUNED_FILE


def load_params(path: str | Path) -> FlockingParams:
    """A flocking parameter file: a TOML table ``[flocking]`` of :class:`FlockingParams`
    names (the others keep their defaults)."""
    with open(path, "rb") as f:
        data = tomllib.load(f)
    if "flocking" not in data or not isinstance(data["flocking"], dict):
        raise ValueError(f"{path}: no [flocking] table")
    return FlockingParams.from_dict(data["flocking"])


def tuned_params(**override: float) -> FlockingParams:
    """The tuned set of ``configs/flocking_tuned.toml``, with ``override`` (e.g. the
    mission's ``v_max`` and run-out) replaced."""
    return dataclasses.replace(load_params(tuned_file()), **override)


def braking_curve(r: ArrayLike, a: float, p: float) -> FloatArray:
    """``D(r, a, p)``: highest speed from which one can stop within ``r`` [m]
    with acceleration ``a`` and a linear final approach of gain ``p``."""
    r = np.asarray(r, dtype=float)
    rp = r * p
    lin = rp < a / p
    return np.where(r <= 0, 0.0, np.where(lin, rp, np.sqrt(np.maximum(2 * a * r - a * a / (p * p), 0.0))))


def flocking_commands(
    p: ArrayLike,
    v: ArrayLike,
    tube: Tube,
    params: FlockingParams = FLOCKING_DEFAULTS,
    *,
    finished: ArrayLike | None = None,
) -> FloatArray:
    """Velocity commands [m/s; (N, 2)] for all agents (vectorised, KD-tree neighbours)."""
    p = np.asarray(p, dtype=float).reshape(-1, 2)
    v = np.asarray(v, dtype=float).reshape(-1, 2)
    n = p.shape[0]
    proj = tube.project(p)
    done = proj.past_finish if finished is None else np.asarray(finished, dtype=bool)
    running = ~done | ((params.exit_distance_m > 0) & (proj.along < tube.length + params.exit_distance_m))
    cmd = np.where(running[:, None], params.v_flock * proj.tangent, 0.0)

    tree = cKDTree(p)
    # the friction range: where the allowed velocity difference is below any that occurs
    dv_max = 2.0 * params.v_max
    reach_frict = params.r0_frict + max(dv_max / params.p_frict,
                                        (dv_max**2 + (params.a_frict / params.p_frict) ** 2) / (2 * params.a_frict))
    reach = max(params.r0_rep, reach_frict)
    pairs = tree.query_pairs(reach, output_type="ndarray")
    if len(pairs):
        a, b = pairs[:, 0], pairs[:, 1]
        rel = p[a] - p[b]
        r = np.linalg.norm(rel, axis=1)
        unit = rel / np.maximum(r, 1e-12)[:, None]
        rep = np.where(r < params.r0_rep, params.p_rep * (params.r0_rep - r), 0.0)[:, None] * unit
        dv = v[b] - v[a]  # v_j - v_i for agent a
        speed = np.linalg.norm(dv, axis=1)
        vmax_f = np.maximum(params.v_frict, braking_curve(r - params.r0_frict, params.a_frict, params.p_frict))
        fr = np.where(speed > vmax_f, params.c_frict * (speed - vmax_f) / np.maximum(speed, 1e-12), 0.0)[:, None] * dv
        acc = np.zeros((n, 2))
        np.add.at(acc, a, rep + fr)
        np.add.at(acc, b, -rep - fr)
        cmd = cmd + acc

    # shill agents: nearest boundary point on each side, moving inward at v_shill
    for side in (+1.0, -1.0):
        dist = proj.radius - side * proj.lateral  # distance to that wall
        inward = -side * proj.normal
        vs = params.v_shill * inward
        dv = vs - v
        speed = np.linalg.norm(dv, axis=1)
        vmax_s = braking_curve(dist - params.r0_shill, params.a_shill, params.p_shill)
        gain = np.where((speed > vmax_s) & ~done, params.c_shill * (speed - vmax_s) / np.maximum(speed, 1e-12), 0.0)
        cmd = cmd + gain[:, None] * dv
    return limit_norm(cmd, params.v_max)
