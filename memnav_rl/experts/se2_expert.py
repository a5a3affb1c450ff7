"""The expert of the SE(2) robot: continuous-lidar mapping, grid planning, pure pursuit.

:class:`SE2Expert` is the :class:`~memnav_rl.experts.expert.AStarExpert` of
:class:`~memnav_rl.envs.se2.SE2NavEnv`. It never reads the true map. Per env, on every reset
and step:

1. **Mapping.** The scan taken at the continuous pose updates an occupancy grid over the
   canvas (:data:`~memnav_rl.experts.occupancy.UNKNOWN` / ``FREE`` / ``OCCUPIED``). Each
   beam is traversed cell by cell (DDA from the continuous origin, float64): every cell it
   enters at a distance ``< d − tol`` (``d`` its reading) is free; if ``d < max_range`` the
   cell it enters at ``d`` is occupied. Near a lattice corner (the ray's crossings of a
   vertical and a horizontal line within ``tol`` of each other) the ray is taken to
   *touch* both edge neighbours and the diagonal cell: they are candidates for the hit but
   not marked free. A hit is marked only when it is unambiguous: exactly one candidate is
   neither known free nor explained (a known obstacle or a cell outside the map). Frees
   are applied for the whole scan before hits. ``tol`` absorbs the float32 readings.
2. **Planning.** Cells whose centre lies within ``inflation`` (default: the robot's radius)
   of a known occupied cell are blocked, the occupied cells themselves included; unknown
   cells count as free. A breadth-first distance field to the goal cell is recomputed only
   when the blocked set grew (the BFS of :mod:`memnav_rl.experts.planner`), and the path
   is read from the robot's cell greedily with the grid expert's tie-break (down < right <
   up < left; the same read-out). For a radius below 0.5 m no cell besides the occupied
   ones is blocked: a cell centre is at least 0.5 m from every square it does not share,
   and a disc of radius ``r < 0.5`` moving between the centres of 4-adjacent free cells
   never reaches an occupied one.
3. **Following.** Pure pursuit on the polyline from the robot's position through the
   centres of the path's next cells: the *carrot* is where that polyline leaves the circle
   of radius ``lookahead`` around the robot (its end if it does not). With ``α`` the
   carrot's bearing and ``D`` its distance, the arc through it tangent to the heading has
   curvature ``κ = 2 sin α / D``; the expert drives ``v = v_max`` (less near the goal, so
   as not to overshoot), ``ω = v κ``, and lowers ``v`` when ``|ω|`` would exceed
   ``w_max``. When ``|α| > turn_angle`` it turns in place, ``v = 0``,
   ``ω = clip(α / dt, ±w_max)``.

It writes ``"expert_action"`` ``[B, 2]`` float32 ``(v, ω)``, ``"expert_primitive"`` ``[B]``
int64 — the env's motion primitive whose one-step end pose is nearest the continuous
action's (position error plus ``heading_weight`` metres per radian of heading error), among
the primitives whose arc does not touch a known obstacle when there is one — and
``"expert_reachable"`` ``[B, 1]`` bool. Where the goal is unreachable on the expert's map
the action is ``(0, 0)`` and the primitive 0.

The batch loop is compiled with numba on one thread, as the grid planner.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Binary, Bounded, Categorical, Composite

from memnav_rl._checks import _positive_float
from memnav_rl.experts._expert_frame import _CopyLabel, _ExpertTransform
from memnav_rl.experts.occupancy import FREE, OCCUPIED, UNKNOWN
from memnav_rl.experts.planner import _UNSEEN, _bfs, _read_out

__all__ = ["SE2Expert", "SE2ExpertPolicy"]

_TOL = 1e-4
_MAX_TOUCH = 64  # cells one beam can touch within 5 m is far below this


@njit(cache=True)
def _traverse(x0, y0, dx, dy, t_end, rows, cols, ts, touch):
    """Cells a ray from ``(x0, y0)`` along unit ``(dx, dy)`` enters before ``t_end``.

    Writes each cell's row, col, entry distance and whether it is only touched (the edge
    neighbours of a near-corner crossing) into the buffers; returns how many.
    """
    cx = math.floor(x0)
    cy = math.floor(y0)
    sx = 1 if dx >= 0 else -1
    sy = 1 if dy >= 0 else -1
    if dx > 0:
        tmx = (cx + 1 - x0) / dx
    elif dx < 0:
        tmx = (x0 - cx) / -dx
    else:
        tmx = math.inf
    if dy > 0:
        tmy = (cy + 1 - y0) / dy
    elif dy < 0:
        tmy = (y0 - cy) / -dy
    else:
        tmy = math.inf
    tdx = 1.0 / abs(dx) if dx != 0 else math.inf
    tdy = 1.0 / abs(dy) if dy != 0 else math.inf
    n = 0
    cap = rows.shape[0]
    while n + 3 <= cap:
        t = min(tmx, tmy)
        if t >= t_end:
            break
        if abs(tmx - tmy) <= _TOL:
            rows[n], cols[n], ts[n], touch[n] = cy, cx + sx, tmx, True
            rows[n + 1], cols[n + 1], ts[n + 1], touch[n + 1] = cy + sy, cx, tmy, True
            cx += sx
            cy += sy
            rows[n + 2], cols[n + 2], ts[n + 2], touch[n + 2] = cy, cx, max(tmx, tmy), False
            n += 3
            tmx += tdx
            tmy += tdy
        elif tmx < tmy:
            cx += sx
            rows[n], cols[n], ts[n], touch[n] = cy, cx, tmx, False
            n += 1
            tmx += tdx
        else:
            cy += sy
            rows[n], cols[n], ts[n], touch[n] = cy, cx, tmy, False
            n += 1
            tmy += tdy
    return n


@njit(cache=True)
def _block(plan, r, c, inflation, extent):
    """Block on ``plan`` every cell of the extent whose centre is within ``inflation`` of
    the square of cell ``(r, c)`` (that cell included)."""
    reach = math.ceil(inflation)
    r0, c0, r1, c1 = extent[0], extent[1], extent[0] + extent[2], extent[1] + extent[3]
    for rr in range(max(r0, r - reach), min(r1, r + reach + 1)):
        ey = max(0.0, abs(rr - r) - 0.5)
        for cc in range(max(c0, c - reach), min(c1, c + reach + 1)):
            ex = max(0.0, abs(cc - c) - 0.5)
            if (rr == r and cc == c) or ex * ex + ey * ey < inflation * inflation:
                plan[rr, cc] = OCCUPIED


@njit(cache=True)
def _map_scan(occ, plan, x, y, theta, scan, beam_offsets, max_range, extent, inflation,
              rows, cols, ts, touch, counts, fresh):
    """Apply one continuous scan to one env's ``occ`` and ``plan``; return how many cells
    ``n`` became occupied, their ``(row, col)`` in ``fresh[:n]`` (``[K, 2]``)."""
    r0, c0, r1, c1 = extent[0], extent[1], extent[0] + extent[2], extent[1] + extent[3]
    rr, cc = math.floor(y), math.floor(x)
    if occ[rr, cc] == UNKNOWN:
        occ[rr, cc] = FREE
    k_beams = scan.shape[0]
    for k in range(k_beams):
        a = theta + beam_offsets[k]
        d = scan[k]
        n = _traverse(x, y, math.cos(a), math.sin(a), min(d, max_range) + _TOL,
                      rows[k], cols[k], ts[k], touch[k])
        counts[k] = n
        for j in range(n):
            if ts[k, j] >= d - _TOL:
                break
            r, c = rows[k, j], cols[k, j]
            if r < r0 or r >= r1 or c < c0 or c >= c1:
                break
            if not touch[k, j] and occ[r, c] == UNKNOWN:
                occ[r, c] = FREE
    n_new = 0
    for k in range(k_beams):
        d = scan[k]
        if d >= max_range - _TOL:
            continue
        n_cand = 0
        cand_r, cand_c = -1, -1
        explained = False
        for j in range(counts[k]):
            t = ts[k, j]
            if t < d - _TOL:
                continue
            if t > d + _TOL:
                break
            r, c = rows[k, j], cols[k, j]
            if r < r0 or r >= r1 or c < c0 or c >= c1:
                explained = True
                break
            state = occ[r, c]
            if state == OCCUPIED:
                explained = True
                break
            if state == UNKNOWN:
                n_cand += 1
                cand_r, cand_c = r, c
        if not explained and n_cand == 1:
            occ[cand_r, cand_c] = OCCUPIED
            _block(plan, cand_r, cand_c, inflation, extent)
            fresh[n_new, 0], fresh[n_new, 1] = cand_r, cand_c
            n_new += 1
    return n_new


@njit(cache=True)
def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


@njit(cache=True)
def _pursue(x, y, theta, gx, gy, buf, n, width, lookahead, turn_angle, v_max, w_max, dt):
    """Pure-pursuit ``(v, ω)`` along the cell path ``buf[:n]`` (flat ids, ``buf[0]`` the
    robot's cell) ending at the goal centre ``(gx, gy)``."""
    px, py = x, y
    tx, ty = gx, gy
    final = True
    for i in range(1, n):
        v = buf[i]
        qx = v % width + 0.5
        qy = v // width + 0.5
        if (qx - x) ** 2 + (qy - y) ** 2 >= lookahead * lookahead:
            # where the segment p -> q leaves the circle: |p + s (q - p) - robot| = L
            ux, uy = qx - px, qy - py
            wx, wy = px - x, py - y
            a = ux * ux + uy * uy
            b = 2.0 * (ux * wx + uy * wy)
            c = wx * wx + wy * wy - lookahead * lookahead
            s = (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
            tx, ty = px + s * ux, py + s * uy
            final = False
            break
        px, py = qx, qy
    dist = math.hypot(tx - x, ty - y)
    if dist < 1e-9:
        return 0.0, 0.0
    alpha = _wrap(math.atan2(ty - y, tx - x) - theta)
    if abs(alpha) > turn_angle:
        return 0.0, min(max(alpha / dt, -w_max), w_max)
    kappa = 2.0 * math.sin(alpha) / dist
    v = v_max
    if final:
        v = min(v, dist / dt)
    w = v * kappa
    if abs(w) > w_max:
        w = w_max if kappa > 0 else -w_max
        v = w_max / abs(kappa)
    return v, w


@njit(cache=True)
def _arc_point(x, y, theta, v, w, t):
    phi = w * t
    half = 0.5 * phi
    chord = v * t * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
    return x + chord * math.cos(theta + half), y + chord * math.sin(theta + half), theta + phi


@njit(cache=True)
def _touches_known(occ, x, y, radius):
    """Whether a disc at ``(x, y)`` overlaps a cell known occupied (exact disc–square test)."""
    r, c = math.floor(y), math.floor(x)
    for i in range(-1, 2):
        ey = 0.0 if i == 0 else (y - r if i < 0 else r + 1 - y)
        for j in range(-1, 2):
            ex = 0.0 if j == 0 else (x - c if j < 0 else c + 1 - x)
            rr, cc = r + i, c + j
            if 0 <= rr < occ.shape[0] and 0 <= cc < occ.shape[1] and occ[rr, cc] == OCCUPIED:
                if ex * ex + ey * ey < radius * radius:
                    return True
    return False


@njit(cache=True)
def _best_primitive(occ, x, y, theta, v, w, prims, dt, radius, n_samples, heading_weight):
    """Index of the primitive whose end pose is nearest that of ``(v, ω)``, preferring those
    whose sampled arc clears the known obstacles."""
    ex, ey, et = _arc_point(x, y, theta, v, w, dt)
    best, best_cost, best_safe = 0, math.inf, False
    for i in range(prims.shape[0]):
        pv, pw = prims[i, 0], prims[i, 1]
        safe = True
        for s in range(1, n_samples + 1):
            qx, qy, _ = _arc_point(x, y, theta, pv, pw, dt * s / n_samples)
            if _touches_known(occ, qx, qy, radius):
                safe = False
                break
        px, py, pt = _arc_point(x, y, theta, pv, pw, dt)
        cost = (px - ex) ** 2 + (py - ey) ** 2 + (heading_weight * _wrap(pt - et)) ** 2
        if (safe and not best_safe) or (safe == best_safe and cost < best_cost):
            best, best_cost, best_safe = i, cost, safe
    return best


@njit(cache=True)
def _label_batch(occ, plan, dist, dirty, queue, path, scans, poses, goals, extents, reset,
                 active, beam_offsets, max_range, inflation, rows, cols, ts, touch, counts,
                 fresh, prims, params, action, primitive, reachable):
    """Map, plan and label every active env. ``params`` = (lookahead, turn_angle, v_max,
    w_max, dt, radius, n_samples, heading_weight)."""
    lookahead, turn_angle, v_max, w_max, dt = params[0], params[1], params[2], params[3], params[4]
    radius, n_samples, heading_weight = params[5], int(params[6]), params[7]
    width = occ.shape[2]
    for b in range(occ.shape[0]):
        if not active[b]:
            continue
        if reset[b]:
            occ[b, :, :] = UNKNOWN
            plan[b, :, :] = UNKNOWN
            dirty[b] = True
        x, y, theta = poses[b, 0], poses[b, 1], poses[b, 2]
        n_new = _map_scan(occ[b], plan[b], x, y, theta, scans[b], beam_offsets, max_range,
                          extents[b], inflation, rows, cols, ts, touch, counts, fresh)
        if n_new > 0:
            dirty[b] = True
        if dirty[b]:
            _bfs(plan[b], dist[b], goals[b, 0], goals[b, 1], extents[b], queue)
            dirty[b] = False
        r, c = math.floor(y), math.floor(x)
        n = 0 if dist[b, r, c] == _UNSEEN else _read_out(plan[b], dist[b], r, c, extents[b], path)
        if n <= 0:
            action[b, 0], action[b, 1] = 0.0, 0.0
            primitive[b] = 0
            reachable[b] = False
            continue
        reachable[b] = True
        gx, gy = goals[b, 1] + 0.5, goals[b, 0] + 0.5
        v, w = _pursue(x, y, theta, gx, gy, path, n, width, lookahead, turn_angle, v_max,
                       w_max, dt)
        action[b, 0], action[b, 1] = v, w
        primitive[b] = _best_primitive(occ[b], x, y, theta, v, w, prims, dt, radius,
                                       n_samples, heading_weight)



def _scan_buffers(k: int) -> dict[str, np.ndarray]:
    """The work arrays of `_map_scan` for K beams: the cells each beam touches (rows, cols,
    entry distances ts, hit flags touch, counts [K]), the cells a scan newly marks occupied
    (fresh [K, 2]: at most one per beam) and the beams' angle offsets [K]."""
    return {
        "fresh": np.zeros((k, 2), np.int64),
        "rows": np.zeros((k, _MAX_TOUCH), np.int64),
        "cols": np.zeros((k, _MAX_TOUCH), np.int64),
        "ts": np.zeros((k, _MAX_TOUCH), np.float64),
        "touch": np.zeros((k, _MAX_TOUCH), np.bool_),
        "counts": np.zeros(k, np.int64),
        "offsets": np.arange(k, dtype=np.float64) * (2 * math.pi / k),
    }


def _write_labels(data: TensorDictBase, action: np.ndarray, primitive: np.ndarray,
                  reachable: np.ndarray) -> TensorDictBase:
    """Write an SE(2) expert's labels into ``data`` on its device: ``"expert_action"``
    [B, 2] float32 from ``action`` [B, 2], ``"expert_primitive"`` [B] int64 and
    ``"expert_reachable"`` [B, 1] bool (copies: the expert reuses its arrays)."""
    device = data.device if data.device is not None else torch.device("cpu")
    data.set("expert_action", torch.from_numpy(action.astype(np.float32)).to(device))
    data.set("expert_primitive", torch.from_numpy(primitive.copy()).to(device))
    data.set("expert_reachable", torch.from_numpy(reachable.copy()).to(device).unsqueeze(-1))
    return data

class SE2Expert(_ExpertTransform):
    """Continuous-lidar occupancy mapping + grid planning + pure pursuit, on every reset and step.

    Args:
        lookahead: pure-pursuit lookahead distance in metres.
        turn_angle: carrot bearing in radians beyond which the expert turns in place,
            in ``(0, π]``.
        inflation: obstacle inflation of the planning grid in metres (``None``: the env's
            robot radius), ``>= 0``.
        heading_weight: metres per radian of heading error when choosing the primitive.

    Reads ``"lidar"`` ``[B, K]``, ``"pose"`` ``[B, 3]`` and ``"goal"`` ``[B, 2]`` (the goal
    cell); writes ``"expert_action"`` ``[B, 2]`` float32 ``(v, ω)`` (``Bounded`` like the
    env's continuous action), ``"expert_primitive"`` ``[B]`` int64 (``Categorical`` over the
    env's primitives) and ``"expert_reachable"`` ``[B, 1]`` bool. The parent must be a
    :class:`~memnav_rl.envs.se2.SE2NavEnv`; from it the expert takes only the canvas shape,
    each map's extent, the lidar geometry, the robot's limits, radius and ``dt``, and the
    primitives — never the grid. Each env's map is cleared when it resets; only envs that
    step (``"_step"``) are updated.

    >>> from torchrl.envs import TransformedEnv
    >>> from memnav_rl.envs import MapSpec, SE2NavEnv
    >>> env = TransformedEnv(SE2NavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[1],
    ...                                seed=0), SE2Expert())
    >>> td = env.rollout(200, SE2ExpertPolicy())
    >>> td["next", "reward"][0, -1].item(), td["next", "reward"].min().item()
    (1.0, 0.0)
    """

    _IN_KEYS = ("lidar", "pose", "goal")
    _OUT_KEYS = ("expert_action", "expert_primitive", "expert_reachable")
    _ENV_ATTRS = ("canvas_shape", "maps", "map_index", "v_max", "w_max", "dt", "primitives",
                 "robot_radius", "num_beams", "max_range")
    _ENV_NAME = "an SE2NavEnv"

    def __init__(
        self,
        lookahead: float = 0.6,
        turn_angle: float = math.pi / 4,
        inflation: float | None = None,
        heading_weight: float = 0.5,
    ) -> None:
        super().__init__()
        self.lookahead = _positive_float("lookahead", lookahead)
        self.turn_angle = _positive_float("turn_angle", turn_angle)
        if self.turn_angle > math.pi:
            raise ValueError(f"turn_angle must be in (0, pi] radians, got {turn_angle!r}")
        if inflation is not None and (
            isinstance(inflation, bool) or not isinstance(inflation, (int, float))
            or not (math.isfinite(inflation) and inflation >= 0)
        ):
            raise ValueError(f"inflation must be None or a finite number >= 0, got {inflation!r}")
        self.inflation = None if inflation is None else float(inflation)
        self.heading_weight = _positive_float("heading_weight", heading_weight)
        self._state: dict | None = None

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add the three expert keys to the observation spec."""
        base = self._base_env()
        shape, device = observation_spec.shape, observation_spec.device
        low = torch.tensor([0.0, -base.w_max]).expand(*shape, 2)
        high = torch.tensor([base.v_max, base.w_max]).expand(*shape, 2)
        observation_spec["expert_action"] = Bounded(low, high, (*shape, 2), device, torch.float32)
        observation_spec["expert_primitive"] = Categorical(
            len(base.primitives), shape, device, torch.int64
        )
        observation_spec["expert_reachable"] = Binary(1, (*shape, 1), device, torch.bool)
        return observation_spec

    # ------------------------------------------------------------------ state
    def _ensure_state(self, n: int):
        base = self._base_env()
        if self._state is None or self._state["occ"].shape[0] != n:
            h, w = base.canvas_shape
            k = base.num_beams
            inflation = base.robot_radius if self.inflation is None else self.inflation
            n_samples = max(1, math.ceil(base.v_max * base.dt / 0.05 - 1e-9))
            self._state = {
                "occ": np.zeros((n, h, w), np.uint8),
                "plan": np.zeros((n, h, w), np.uint8),
                "dist": np.full((n, h, w), _UNSEEN, np.int32),
                "dirty": np.ones(n, np.bool_),
                "queue": np.zeros(h * w, np.int64),
                "path": np.zeros(h * w, np.int64),
                "goal": np.zeros((n, 2), np.int64),
                "extent": np.tile(np.array([0, 0, h, w], np.int64), (n, 1)),
                **_scan_buffers(k),
                "prims": base.primitives.numpy().astype(np.float64),
                "params": np.array([
                    self.lookahead, self.turn_angle, base.v_max, base.w_max, base.dt,
                    base.robot_radius, n_samples, self.heading_weight,
                ], np.float64),
                "inflation": float(inflation),
                "max_range": float(base.max_range),
                "shapes": np.array([m.shape for m in base.maps], dtype=np.int64),
                "action": np.zeros((n, 2), np.float64),
                "primitive": np.zeros(n, np.int64),
                "reachable": np.zeros(n, np.bool_),
                "seen": np.zeros(n, np.bool_),
            }
        return base

    @property
    def occupancy(self) -> torch.Tensor:
        """``[B, H, W]`` uint8 copy of the expert's maps: 0 unknown, 1 free, 2 occupied."""
        if self._state is None:
            raise RuntimeError("SE2Expert has no state yet: reset its env first")
        return torch.from_numpy(self._state["occ"].copy())

    # ------------------------------------------------------------------ labelling
    def _label(self, data: TensorDictBase, reset: np.ndarray, active: np.ndarray) -> TensorDictBase:
        self._check_inputs(data)
        st = self._state
        pending = active & ~reset
        if pending.any() and not st["seen"][pending].all():
            raise ValueError("SE2Expert: an env's first observation must be a reset")
        lidar = data.get("lidar").detach().cpu().numpy().astype(np.float64)
        pose = data.get("pose").detach().cpu().numpy().astype(np.float64)
        if reset.any():
            st["goal"][reset] = data.get("goal").detach().cpu().numpy()[reset]
            st["seen"] |= reset
        _label_batch(
            st["occ"], st["plan"], st["dist"], st["dirty"], st["queue"], st["path"], lidar, pose,
            st["goal"], st["extent"], reset, active, st["offsets"], st["max_range"],
            st["inflation"], st["rows"], st["cols"], st["ts"], st["touch"], st["counts"],
            st["fresh"], st["prims"], st["params"], st["action"], st["primitive"], st["reachable"],
        )
        return _write_labels(data, st["action"], st["primitive"], st["reachable"])

    def _label_reset(
        self, tensordict_reset: TensorDictBase, n: int, mask: torch.Tensor | None
    ) -> TensorDictBase:
        base = self._ensure_state(n)
        reset = np.ones(n, np.bool_) if mask is None else mask.reshape(n).cpu().numpy()
        st = self._state
        shapes = st["shapes"][base.map_index.cpu().numpy()]
        st["extent"][reset, 2:] = shapes[reset]
        return self._label(tensordict_reset, reset, reset.copy())

    def _label_step(
        self, next_tensordict: TensorDictBase, stepping: torch.Tensor | None
    ) -> TensorDictBase:
        n = self._state["occ"].shape[0]
        active = np.ones(n, np.bool_) if stepping is None else stepping.reshape(n).cpu().numpy()
        return self._label(next_tensordict, np.zeros(n, np.bool_), active)


class SE2ExpertPolicy(TensorDictModule):
    """Drive by the SE(2) expert: copy its label to ``"action"``.

    Args:
        action: ``"continuous"`` copies ``"expert_action"`` ``[B, 2]``; ``"primitives"``
            copies ``"expert_primitive"`` ``[B]`` (match the env's ``action``).

    >>> from tensordict import TensorDict
    >>> td = TensorDict(expert_primitive=torch.tensor([3, 0]), batch_size=[2])
    >>> SE2ExpertPolicy("primitives")(td)["action"]
    tensor([3, 0])
    """

    def __init__(self, action: str = "continuous") -> None:
        keys = {"continuous": "expert_action", "primitives": "expert_primitive"}
        if action not in keys:
            raise ValueError(f"action must be one of {tuple(keys)}, got {action!r}")
        super().__init__(_CopyLabel(), in_keys=[keys[action]], out_keys=["action"])
