"""Tests of memnav_rl.envs.se2: kinematics, lidar, collision geometry, specs, seeding."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from memnav_rl.envs import MapSpec
from memnav_rl.envs.lidar import lidar_scan
from memnav_rl.envs.se2 import (
    DEFAULT_PRIMITIVES,
    SE2NavEnv,
    disc_collides,
    se2_lidar_scan,
    unicycle_step,
)


# ------------------------------------------------------------------ kinematics
def test_unicycle_step_matches_the_closed_form_arc():
    gen = torch.Generator().manual_seed(0)
    n = 200
    pose = torch.rand(n, 3, generator=gen, dtype=torch.float64) * torch.tensor([10, 10, 6.0]) - \
        torch.tensor([0, 0, 3.0])
    v = torch.rand(n, generator=gen, dtype=torch.float64) * 2
    w = (torch.rand(n, generator=gen, dtype=torch.float64) - 0.5) * 6
    w = torch.where(w.abs() < 0.1, 0.1, w)
    dt = 0.7
    out = unicycle_step(pose, v, w, dt)
    th, th1 = pose[:, 2], pose[:, 2] + w * dt
    x = pose[:, 0] + v / w * (torch.sin(th1) - torch.sin(th))
    y = pose[:, 1] - v / w * (torch.cos(th1) - torch.cos(th))
    assert torch.allclose(out[:, 0], x, atol=1e-12)
    assert torch.allclose(out[:, 1], y, atol=1e-12)
    wrapped = torch.remainder(th1 + math.pi, 2 * math.pi) - math.pi
    assert torch.allclose(out[:, 2], wrapped, atol=1e-12)
    assert (out[:, 2] >= -math.pi).all() and (out[:, 2] < math.pi).all()


def test_unicycle_step_is_the_straight_line_at_zero_turn_rate_and_continuous_near_it():
    pose = torch.tensor([[1.0, 2.0, 0.3]], dtype=torch.float64)
    v = torch.tensor([1.5], dtype=torch.float64)
    straight = unicycle_step(pose, v, torch.zeros(1, dtype=torch.float64), 2.0)
    expected = torch.tensor([[1 + 3 * math.cos(0.3), 2 + 3 * math.sin(0.3), 0.3]], dtype=torch.float64)
    assert torch.allclose(straight, expected, atol=1e-14)
    for eps in (1e-12, 1e-8, 1e-5):
        near = unicycle_step(pose, v, torch.tensor([eps], dtype=torch.float64), 2.0)
        assert torch.isfinite(near).all()
        # first order in eps: the chord turns by eps*dt/2 and shortens by O(eps^2)
        assert (near - straight)[0, :2].abs().max() <= 3 * 2 * eps * 2.0 + 1e-14


def test_unicycle_step_agrees_with_fine_euler_integration():
    pose = torch.tensor([[0.5, -1.0, 2.0]], dtype=torch.float64)
    v, w, dt = torch.tensor([0.8], dtype=torch.float64), torch.tensor([-1.3], dtype=torch.float64), 1.5
    p = pose.clone()
    n = 200_000
    h = dt / n
    th = pose[0, 2] + w[0] * h * (torch.arange(n, dtype=torch.float64) + 0.5)  # midpoint rule
    p_xy = pose[0, :2] + (v[0] * h) * torch.stack([torch.cos(th).sum(), torch.sin(th).sum()])
    exact = unicycle_step(p, v, w, dt)[0]
    assert torch.allclose(exact[:2], p_xy, atol=1e-8)


def test_env_step_moves_along_the_exact_arc():
    env = SE2NavEnv([MapSpec("parallel_walls", 4, 0, margin=4)], batch_size=[1], seed=0)
    td = env.reset()
    start = env.pose
    td["action"] = torch.tensor([[0.6, 1.2]])
    td = env.step(td)
    expected = unicycle_step(start, torch.tensor([0.6], dtype=torch.float64),
                             torch.tensor([1.2], dtype=torch.float64), env.dt)
    assert torch.allclose(env.pose, expected, atol=1e-7)  # the action is float32
    assert torch.allclose(td["next", "pose"], expected.float(), atol=1e-6)


# ------------------------------------------------------------------ lidar
def _march(grid: np.ndarray, pose, num_beams=144, max_range=5.0, h=1e-3) -> np.ndarray:
    """Brute force: sample each ray every ``h`` metres; the first sample inside an occupied
    cell (or outside the grid) gives the reading."""
    x0, y0, th = pose
    t = np.arange(1, int(max_range / h) + 1) * h
    ang = th + np.arange(num_beams) * (2 * math.pi / num_beams)
    xs = x0 + np.cos(ang)[:, None] * t
    ys = y0 + np.sin(ang)[:, None] * t
    r, c = np.floor(ys).astype(int), np.floor(xs).astype(int)
    inside = (r >= 0) & (r < grid.shape[0]) & (c >= 0) & (c < grid.shape[1])
    occ = ~inside | grid[np.clip(r, 0, grid.shape[0] - 1), np.clip(c, 0, grid.shape[1] - 1)]
    first = np.where(occ.any(1), occ.argmax(1), -1)
    return np.where(first >= 0, t[first], max_range), xs, ys


def _random_free_poses(grid: np.ndarray, n: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    free = np.argwhere(~grid)
    out = []
    for i in rng.integers(len(free), size=n):
        r, c = free[i]
        out.append((c + rng.random(), r + rng.random(), rng.uniform(-math.pi, math.pi)))
    return out


@pytest.mark.parametrize("spec", [MapSpec("cul_de_sac", 3, 90), MapSpec("parallel_walls", 5, 180)])
def test_lidar_matches_a_fine_ray_march(spec):
    """Tolerance: the march overshoots a hit by at most its step h = 1e-3 m, and never
    undershoots (the float32 cast adds < 1e-4). A march can miss a cell a ray only clips
    (chord < h) near a cell corner; those beams are only checked for exact <= march."""
    h = 1e-3
    grid = spec.build()[0]
    poses = _random_free_poses(grid, 12, seed=1)
    z = se2_lidar_scan(torch.as_tensor(grid)[None].expand(len(poses), -1, -1).contiguous(),
                       torch.tensor(poses, dtype=torch.float64)).numpy()
    checked = 0
    for i, pose in enumerate(poses):
        ref, _, _ = _march(grid, pose, h=h)
        assert (z[i] <= ref + 1e-4).all()
        ang = pose[2] + np.arange(144) * (2 * math.pi / 144)
        hx, hy = pose[0] + np.cos(ang) * z[i], pose[1] + np.sin(ang) * z[i]
        corner = (np.abs(hx - np.round(hx)) < 2 * h) & (np.abs(hy - np.round(hy)) < 2 * h)
        ok = ~corner
        assert (ref[ok] - z[i][ok] <= h + 1e-4).all()
        checked += ok.sum()
    assert checked >= 0.97 * len(poses) * 144


def _slab(grid: np.ndarray, pose, num_beams=144, max_range=5.0) -> np.ndarray:
    """Exact reference, independent of the DDA: the ray's entry distance into every occupied
    square (slab method, float64, the map's outside as a ring of occupied squares)."""
    occ = np.argwhere(np.pad(grid, 1, constant_values=True)) - 1  # (row, col)
    x0, y0, th = pose
    ang = th + np.arange(num_beams) * (2 * math.pi / num_beams)
    dx, dy = np.cos(ang)[:, None], np.sin(ang)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx0, tx1 = (occ[:, 1] - x0) / dx, (occ[:, 1] + 1 - x0) / dx
        ty0, ty1 = (occ[:, 0] - y0) / dy, (occ[:, 0] + 1 - y0) / dy
    t_in = np.maximum(np.minimum(tx0, tx1), np.minimum(ty0, ty1))
    t_out = np.minimum(np.maximum(tx0, tx1), np.maximum(ty0, ty1))
    entered = (t_out > t_in) & (t_out > 0)
    return np.minimum(np.where(entered, np.maximum(t_in, 0.0), np.inf).min(axis=1), max_range)


def test_lidar_matches_an_exact_slab_test_against_every_occupied_square():
    grid = MapSpec("cul_de_sac", 5, 270).build()[0]
    poses = _random_free_poses(grid, 10, seed=7)
    z = se2_lidar_scan(torch.as_tensor(grid)[None].expand(len(poses), -1, -1).contiguous(),
                       torch.tensor(poses, dtype=torch.float64)).numpy()
    err = max(np.abs(z[i] - _slab(grid, pose)).max() for i, pose in enumerate(poses))
    assert err < 1e-4  # float32 coordinates


def test_lidar_is_egocentric_a_heading_turn_shifts_the_beams():
    grid = MapSpec("cul_de_sac", 6, 270).build()[0]
    pose = _random_free_poses(grid, 1, seed=3)[0]
    g = torch.as_tensor(grid)[None]
    z0 = se2_lidar_scan(g, torch.tensor([pose], dtype=torch.float64))[0]
    turned = (pose[0], pose[1], pose[2] + 7 * math.radians(2.5))
    z7 = se2_lidar_scan(g, torch.tensor([turned], dtype=torch.float64))[0]
    assert torch.allclose(z7, torch.roll(z0, -7), atol=1e-4)


def test_lidar_at_a_cell_centre_equals_the_grid_lidar_off_the_diagonals():
    """At a cell centre facing +x the beams are the grid lidar's. The grid lidar lets a ray
    through an exact lattice corner touch the edge neighbours (they block it); the SE(2)
    lidar enters only the diagonal cell, so the diagonal beams (k = 18 mod 36) may differ."""
    grid = MapSpec("cul_de_sac", 4, 0).build()[0]
    free = np.argwhere(~grid)
    g = torch.as_tensor(grid)[None].expand(len(free), -1, -1).contiguous()
    pose = torch.tensor([[c + 0.5, r + 0.5, 0.0] for r, c in free], dtype=torch.float64)
    z = se2_lidar_scan(g, pose)
    ref = lidar_scan(g, torch.as_tensor(free, dtype=torch.int64))
    off = torch.ones(144, dtype=torch.bool)
    off[18::36] = False
    assert torch.allclose(z[:, off], ref[:, off], atol=1e-5)
    assert (z[:, ~off] >= ref[:, ~off] - 1e-5).all()


# ------------------------------------------------------------------ collision geometry
def _one_wall():
    grid = torch.zeros(1, 5, 5, dtype=torch.bool)
    grid[0, 2, 2] = True  # the square x in [2, 3], y in [2, 3]
    return grid


@pytest.mark.parametrize(
    ("xy", "hit"),
    [
        ((1.76, 2.5), True),    # 0.24 m from the left face
        ((1.75, 2.5), False),   # exactly touching is no overlap
        ((1.7, 2.5), False),
        ((2.5, 3.24), True),    # 0.24 m below the bottom face (y grows with the row)
        ((3.26, 2.1), False),   # 0.26 m right of the right face
        ((2.5, 2.5), True),     # inside
        ((1.8, 1.8), False),    # corner: |d| = 0.283 although both offsets are < 0.25
        ((2.0 - 0.25 / math.sqrt(2) + 1e-6, 2.0 - 0.25 / math.sqrt(2) + 1e-6), True),
        ((2.0 - 0.25 / math.sqrt(2) - 1e-6, 2.0 - 0.25 / math.sqrt(2) - 1e-6), False),
        ((3.0 + 0.15, 3.0 + 0.19), True),   # bottom-right corner: hypot(0.15, 0.19) = 0.242
        ((3.0 + 0.15, 3.0 + 0.21), False),  # hypot(0.15, 0.21) = 0.258
    ],
)
def test_disc_square_collision_hand_worked_cases(xy, hit):
    assert disc_collides(_one_wall(), torch.tensor([xy], dtype=torch.float64), 0.25).item() is hit


def test_disc_collides_treats_outside_the_grid_as_occupied():
    grid = torch.zeros(1, 3, 3, dtype=torch.bool)
    pts = torch.tensor([[[0.2, 1.5], [0.3, 1.5], [1.5, 2.8], [1.5, 2.7]]], dtype=torch.float64)
    assert disc_collides(grid, pts, 0.25).tolist() == [[True, False, True, False]]


def test_driving_into_the_closed_end_collides_at_the_hand_worked_step():
    """Cul-de-sac of length 4 at orientation 0: the robot starts at x = 3.5 on the axis
    (y = 4.5) facing +x; the closing wall's face is x = 10, so the disc touches it with
    its centre at 9.75. At 0.5 m per step, step 13 (from 9.5 to 10.0) collides, the robot
    stays at 9.5; steps 1..12 do not."""
    env = SE2NavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[1], seed=0)
    td = env.reset()
    for step in range(1, 14):
        td["action"] = torch.tensor([[1.0, 0.0]])
        td = env.step(td)["next"]
        if step < 13:
            assert td["reward"].item() == 0.0 and not td["done"].item()
    assert td["reward"].item() == -1.0 and td["terminated"].item()
    assert td["pose"].tolist() == [[9.5, 4.5, 0.0]]


def test_a_step_whose_end_pose_is_free_still_collides_through_a_wall():
    """3 m per step: from x = 3.5 to 6.5 (inside the corridor), then to 9.5, beyond the
    closing wall at x in [7, 8]: the end pose is free, the arc is not."""
    env = SE2NavEnv([MapSpec("cul_de_sac", 1, 0)], batch_size=[1], seed=0, v_max=3.0, dt=1.0)
    td = env.reset()
    td["action"] = torch.tensor([[3.0, 0.0]])
    td = env.step(td)["next"]
    assert td["reward"].item() == 0.0
    free_end = disc_collides(env.grid, torch.tensor([[9.5, 4.5]], dtype=torch.float64), 0.25)
    assert not free_end.item()
    td["action"] = torch.tensor([[3.0, 0.0]])
    td = env.step(td)["next"]
    assert td["reward"].item() == -1.0 and td["pose"][0, 0].item() == 6.5


def test_turning_in_place_beside_a_wall_never_collides():
    env = SE2NavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[1], seed=0, max_steps=50)
    td = env.reset()
    for _ in range(12):  # into the corridor, 0.5 m from each side wall
        td["action"] = torch.tensor([[1.0, 0.0]])
        td = env.step(td)["next"]
    for _ in range(20):
        td["action"] = torch.tensor([[0.0, env.w_max]])
        td = env.step(td)["next"]
        assert td["reward"].item() == 0.0


# ------------------------------------------------------------------ goal, observation
def test_goal_is_reached_at_the_hand_worked_step_and_bearing_is_robot_frame():
    """Parallel walls of length 4: start x = 3.5, goal x = 12.5 on y = 4.5: after 17 steps
    of 0.5 m the robot is 0.5 m from the goal: success (+1, terminated)."""
    env = SE2NavEnv([MapSpec("parallel_walls", 4, 0)], batch_size=[1], seed=0)
    td = env.reset()
    assert td["goal_distance"].item() == 9.0 and td["goal_bearing"].item() == 0.0
    assert td["goal_heading"].item() == pytest.approx(math.pi)  # atan2(y - y_g, x - x_g)
    td["action"] = torch.tensor([[0.0, math.pi / 2]])           # turn +45 degrees in place
    td = env.step(td)["next"]
    assert td["goal_bearing"].item() == pytest.approx(-math.pi / 4, abs=1e-6)
    td["action"] = torch.tensor([[0.0, -math.pi / 2]])
    td = env.step(td)["next"]
    for step in range(1, 18):
        td["action"] = torch.tensor([[1.0, 0.0]])
        td = env.step(td)["next"]
        assert td["reward"].item() == (1.0 if step == 17 else 0.0)
    assert td["terminated"].item()
    assert td["observation"][0, -2:].tolist() == pytest.approx([0.5, 0.0], abs=1e-6)
    assert td["position"].tolist() == [[4, 12]] and td["goal"].tolist() == [[4, 12]]


def test_truncation_at_max_steps():
    env = SE2NavEnv([MapSpec("cul_de_sac", 2, 90)], batch_size=[2], seed=0, max_steps=[3, 5])
    td = env.reset()
    truncated = []
    for _ in range(5):
        td["action"] = torch.tensor([[0.0, 1.0], [0.0, -1.0]])
        td = env.step(td)["next"]
        truncated.append(td["truncated"].squeeze(-1).tolist())
    assert truncated == [[False, False], [False, False], [True, False], [True, False],
                         [True, True]]


def test_primitive_actions_apply_the_table():
    env = SE2NavEnv([MapSpec("parallel_walls", 3, 0, margin=4)], batch_size=[len(DEFAULT_PRIMITIVES)],
                    action="primitives", seed=0)
    td = env.reset()
    start = env.pose
    td["action"] = torch.arange(len(DEFAULT_PRIMITIVES))
    env.step(td)
    vw = torch.tensor(DEFAULT_PRIMITIVES, dtype=torch.float64) * torch.tensor([env.v_max, env.w_max])
    assert torch.allclose(env.pose, unicycle_step(start, vw[:, 0], vw[:, 1], env.dt), atol=1e-6)


# ------------------------------------------------------------------ specs, seeding, errors
@pytest.mark.parametrize("action", ["continuous", "primitives"])
def test_check_env_specs(action):
    env = SE2NavEnv("train", batch_size=[4], seed=0, action=action, start_heading="random")
    check_env_specs(env, seed=0)


def test_seeded_runs_are_identical_and_seeds_matter():
    def run(seed):
        env = SE2NavEnv("interp", batch_size=[6], seed=seed, start_heading="random", max_steps=20)
        gen = torch.Generator().manual_seed(5)
        td = env.reset()
        out = []
        for _ in range(40):
            td["action"] = torch.rand(6, 2, generator=gen) * torch.tensor([env.v_max, 2 * env.w_max]) \
                - torch.tensor([0.0, env.w_max])
            _, td = env.step_and_maybe_reset(td)
            out.append(torch.cat([td["pose"], td["lidar"]], -1))
        return torch.stack(out)

    a, b = run(3), run(3)
    assert torch.equal(a, b)
    assert not torch.equal(a, run(4))


def test_partial_reset_leaves_the_other_envs_alone():
    env = SE2NavEnv("train", batch_size=[3], seed=0, sampling="cycle")
    td = env.reset()
    td["action"] = torch.tensor([[1.0, 0.3]] * 3)
    td = env.step(td)["next"]
    before = env.pose
    td = env.reset(td.clone().set("_reset", torch.tensor([[False], [True], [False]])))
    after = env.pose
    assert torch.equal(after[[0, 2]], before[[0, 2]])
    assert not torch.equal(after[1], before[1])
    assert td["is_init"].squeeze(-1).tolist() == [False, True, False]
    # only the reset env is traced again; every reading is still that of its pose (up to
    # the last bit: vectorised sin/cos may round differently on batches of other sizes)
    assert torch.allclose(td["lidar"], se2_lidar_scan(env.grid, env.pose), atol=1e-5)


def test_lidar_rejects_poses_outside_the_grid():
    with pytest.raises(ValueError, match="inside"):
        se2_lidar_scan(torch.zeros(1, 3, 3, dtype=torch.bool),
                       torch.tensor([[3.5, 1.0, 0.0]], dtype=torch.float64))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"robot_radius": 0.5}, "robot_radius"),
        ({"robot_radius": -1}, "robot_radius"),
        ({"dt": 0}, "dt"),
        ({"v_max": float("nan")}, "v_max"),
        ({"action": "discrete"}, "action"),
        ({"primitives": [(2.0, 0.0)]}, "primitives"),
        ({"primitives": [1, 2]}, "primitives"),
        ({"start_heading": "north"}, "start_heading"),
        ({"sampling": "sorted"}, "sampling"),
        ({"max_steps": 0}, "max_steps"),
        ({"batch_size": [2, 2]}, "batch_size"),
        ({"num_beams": 0}, "num_beams"),
    ],
)
def test_constructor_errors_name_the_argument(kwargs, match):
    args = {"maps": "train", "batch_size": [2], **kwargs}
    with pytest.raises(ValueError, match=match):
        SE2NavEnv(**args)


@pytest.mark.parametrize(
    ("action_mode", "action", "match"),
    [
        ("continuous", torch.tensor([[1.5, 0.0]]), "v in"),
        ("continuous", torch.tensor([[0.5, -2.0]]), "omega"),
        ("continuous", torch.tensor([[float("nan"), 0.0]]), "finite"),
        ("continuous", torch.tensor([[[1.0, 0.0]]]), "shape"),
        ("continuous", torch.tensor([[1, 0]]), "float tensor"),
        ("primitives", torch.tensor([7]), "0..6"),
        ("primitives", torch.tensor([1.0]), "int64"),
    ],
)
def test_bad_actions_raise(action_mode, action, match):
    env = SE2NavEnv("train", batch_size=[1], seed=0, action=action_mode)
    td = env.reset()
    td["action"] = action
    with pytest.raises(ValueError, match=match):
        env.step(td)


def test_partial_step_moves_only_the_stepping_envs():
    env = SE2NavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[2], seed=0)
    td = env.reset()
    start = env.pose
    td["action"] = torch.tensor([[1.0, 0.5], [1.0, 0.5]])
    td["_step"] = torch.tensor([[True], [False]])
    out = env.step(td)["next"]
    assert not torch.equal(env.pose[0], start[0]) and torch.equal(env.pose[1], start[1])
    assert out["step_count"].squeeze(-1).tolist() == [1, 0]
    assert out["reward"].squeeze(-1).tolist() == [0.0, 0.0]
