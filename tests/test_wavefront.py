"""The torch wavefront planner: hand-worked cases, and the numba planner's labels everywhere.

The numba :class:`IncrementalPlanner` is itself tested against the reference A*
(tests/test_planner.py); here the torch planner must reproduce it exactly (labels,
reachability, maps and the number of searches) on every train and interp map under a
learner-like driver, and on random worlds with offset map boxes and unreachable goals.
The device tests run the env, the lidar, the expert and a policy with every tensor on
the env's device and no host copy of the batch (CPU here; the same on CUDA where present).
"""

from __future__ import annotations

import collections

import numpy as np
import pytest
import torch
from tensordict import TensorDictBase
from torch.overrides import TorchFunctionMode
from torchrl.envs import Compose, TransformedEnv

from memnav_rl.envs import GridNavEnv
from memnav_rl.envs.lidar import beam_table, lidar_scan
from memnav_rl.experts import (
    ACTION_DELTAS,
    UNREACHABLE_ACTION,
    AStarExpert,
    IncrementalPlanner,
    WavefrontPlanner,
    wavefront_distance,
)
from memnav_rl.modules import make_policy
from memnav_rl.modules import memory as memory_module

_CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
_DEVICES = ["cpu", pytest.param("cuda", marks=_CUDA)]


def _bfs(free: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """Plain queue BFS, the independent check of the wavefront."""
    dist = np.full(free.shape, -1, dtype=np.int64)
    if not free[goal]:
        return dist
    dist[goal] = 0
    queue = collections.deque([goal])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ACTION_DELTAS:
            s = (r + dr, c + dc)
            if 0 <= s[0] < free.shape[0] and 0 <= s[1] < free.shape[1] and free[s] and dist[s] < 0:
                dist[s] = dist[r, c] + 1
                queue.append(s)
    return dist


def test_wavefront_distance_by_hand_and_against_bfs():
    free = torch.ones(2, 3, 4, dtype=torch.bool)
    free[:, 0:2, 1] = False
    free[1, 0, 0] = False  # env 1's goal is a wall: nothing is reachable
    dist = wavefront_distance(free, torch.tensor([[0, 0], [0, 0]]))
    assert dist.dtype == torch.int32
    assert dist[0].tolist() == [[0, -1, 6, 7], [1, -1, 5, 6], [2, 3, 4, 5]]
    assert (dist[1] == -1).all()
    # random grids, longer than the 8 iterations between two convergence checks
    rng = np.random.default_rng(0)
    grids = rng.random((6, 17, 19)) > 0.3
    goals = np.array([np.argwhere(g)[rng.integers(len(np.argwhere(g)))] for g in grids])
    got = wavefront_distance(torch.as_tensor(grids), torch.as_tensor(goals)).numpy()
    for b in range(6):
        np.testing.assert_array_equal(got[b], _bfs(grids[b], tuple(goals[b])))
    assert got.max() > 16
    with pytest.raises(ValueError, match=r"free must be a \[m, H, W\] bool"):
        wavefront_distance(free.int(), torch.zeros(2, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"goal must have shape \[2, 2\]"):
        wavefront_distance(free, torch.zeros(3, 2, dtype=torch.int64))


@pytest.mark.parametrize("planner_cls", [WavefrontPlanner, IncrementalPlanner])
def test_hand_worked_detour_replans_once(planner_cls):
    # 5 x 16, border walls, a wall (1..2, 9) across row 2; robot (2, 1), goal (2, 14).
    # All unknown at first: straight right (13 moves). At (2, 4) beam 0 enters (2, 9) at
    # 4.5 m < 5 m: a new obstacle on the plan ahead -> one search. The detour via row 3 is
    # 2 moves longer; down (0) is the lowest first action of such a path. From (3, 4) right
    # to (3, 14) (right < up at every tie), then up.
    grid = torch.ones(1, 5, 16, dtype=torch.bool)
    grid[0, 1:4, 1:15] = False
    grid[0, 1:3, 9] = True
    pos, goal = np.array([[2, 1]]), np.array([[2, 14]])
    planner = planner_cls(1, (5, 16))
    actions, reset = [], [True]
    while not (pos == goal).all() and len(actions) < 30:
        a, ok = planner.observe(lidar_scan(grid, torch.as_tensor(pos)), pos, goal, reset=reset)
        reset = [False]
        assert bool(ok[0])
        actions.append(int(a[0]))
        pos = pos + np.array(ACTION_DELTAS)[actions[-1]]
    assert actions == [1, 1, 1, 0] + [1] * 10 + [2]
    assert np.asarray(planner.num_searches).tolist() == [2]
    # standing on the goal: reachable, the fixed label
    a, ok = planner.observe(lidar_scan(grid, torch.as_tensor(pos)), pos)
    assert (int(a[0]), bool(ok[0])) == (UNREACHABLE_ACTION, True)


@pytest.mark.parametrize("planner_cls", [WavefrontPlanner, IncrementalPlanner])
def test_hand_worked_obstacle_behind_the_robot_and_one_scan_per_cell(planner_cls):
    # 7 x 16 room, border walls, goal (3, 14). Not a drivable trajectory: the positions
    # jump along the plan, to reach the case of a new obstacle on the plan behind the robot.
    room = torch.ones(1, 7, 16, dtype=torch.bool)
    room[0, 1:-1, 1:-1] = False
    wall = room.clone()
    wall[0, 3, 8] = True
    goal = np.array([[3, 14]])
    planner = planner_cls(1, (7, 16))

    def observe(grid, cell, reset=None):
        pos = np.array([cell])
        a, ok = planner.observe(lidar_scan(grid, torch.as_tensor(pos)), pos, goal, reset=reset)
        return int(a[0]), bool(ok[0]), np.asarray(planner.num_searches).tolist()

    # all unknown beyond 5 m: the plan runs straight right along row 3, (3, 1) ... (3, 14)
    assert observe(room, (3, 1), [True]) == (1, True, [1])
    assert np.asarray(planner.occupancy)[0, 3, 6:9].tolist() == [1, 0, 0]  # 4.5 m, 5.5, 6.5
    # at (3, 12), plan index 11, the 180° beam hits (3, 8) at 3.5 m: on the plan, but behind
    # the robot, so the plan ahead still holds (no search)
    assert observe(wall, (3, 12)) == (1, True, [1])
    assert np.asarray(planner.occupancy)[0, 3, 8] == 2
    # back at (3, 2), plan index 1: the plan from there runs into (3, 8), so the robot is off
    # its usable part; re-read, blocked, one search. Shortest way round: 14 moves, down first
    assert observe(wall, (3, 2)) == (0, True, [2])

    # one scan per cell and episode: a second scan at the same cell is not mapped, even one
    # that reads further (a wall at (3, 3) first hides the cells behind it)
    near = room.clone()
    near[0, 3, 3] = True
    planner = planner_cls(1, (7, 16))
    observe(near, (3, 1), [True])
    before = np.asarray(planner.occupancy).copy()
    assert before[0, 3, 3:5].tolist() == [2, 0]
    observe(room, (3, 1))
    np.testing.assert_array_equal(np.asarray(planner.occupancy), before)


def _offset_worlds(rng, n_env, canvas, density, kind="walled"):
    """Random maps of random sizes at random places on a canvas, and the grid the lidar
    sees: ``"walled"``, a wall ring inside each map; ``"open"``, no ring (the beams reach
    the map's edge, beyond it is wall); ``"beyond"``, no ring and the world goes on past
    the map's edge with random obstacles that the lidar sees but the robot may not enter
    (the planner's extent is only part of the world)."""
    walled = kind == "walled"
    hc, wc = canvas
    grid = np.ones((n_env, hc, wc), dtype=bool)
    extents = np.zeros((n_env, 4), dtype=np.int64)
    starts = np.zeros((n_env, 2), dtype=np.int64)
    goals = np.zeros((n_env, 2), dtype=np.int64)
    for b in range(n_env):
        h, w = int(rng.integers(5, hc + 1)), int(rng.integers(5, wc + 1))
        r0, c0 = int(rng.integers(0, hc - h + 1)), int(rng.integers(0, wc - w + 1))
        g = rng.random((h, w)) < density
        if walled:
            g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = True
        free = np.argwhere(~g)
        while len(free) < 2:
            g[int(walled) : h - int(walled), int(walled) : w - int(walled)] = False
            free = np.argwhere(~g)
        i, j = rng.choice(len(free), 2, replace=False)
        grid[b, r0 : r0 + h, c0 : c0 + w] = g
        extents[b] = (r0, c0, h, w)
        starts[b], goals[b] = free[i] + (r0, c0), free[j] + (r0, c0)
    seen = grid.copy()
    if kind == "beyond":
        rows, cols = np.arange(hc)[None, :, None], np.arange(wc)[None, None, :]
        r0, c0, h, w = (extents[:, k, None, None] for k in range(4))
        outside = (rows < r0) | (rows >= r0 + h) | (cols < c0) | (cols >= c0 + w)
        seen[outside] = rng.random(int(outside.sum())) < density
    return grid, extents, starts, goals, seen


@pytest.mark.parametrize("kind", ["walled", "open", "beyond"])
@pytest.mark.parametrize("device", _DEVICES)
def test_equals_numba_on_random_worlds_with_offsets_and_inactive_envs(device, kind):
    rng = np.random.default_rng(1)
    n_env, canvas = 24, (14, 16)
    grid, extents, pos, goals, seen = _offset_worlds(rng, n_env, canvas, 0.25, kind)
    numba = IncrementalPlanner(n_env, canvas)
    wave = WavefrontPlanner(n_env, canvas, device=device)
    reset = np.ones(n_env, dtype=bool)
    moves = np.array(ACTION_DELTAS)
    n_unreachable = n_reset = 0
    for step in range(120):
        scan = lidar_scan(torch.as_tensor(seen), torch.as_tensor(pos))
        active = rng.random(n_env) < 0.9
        a1, ok1 = numba.observe(scan, pos, goals, extents, reset=reset, active=active)
        a2, ok2 = wave.observe(scan.to(device), pos, goals, extents, reset=reset, active=active)
        assert a2.device.type == device
        np.testing.assert_array_equal(a2.cpu().numpy(), a1, err_msg=f"step {step}")
        np.testing.assert_array_equal(ok2.cpu().numpy(), ok1, err_msg=f"step {step}")
        np.testing.assert_array_equal(wave.occupancy.cpu().numpy(), numba.occupancy)
        np.testing.assert_array_equal(wave.num_searches.cpu().numpy(), numba.num_searches)
        n_unreachable += int((~ok1).sum())
        n_reset += int(reset.sum())
        drive = np.where(rng.random(n_env) < 0.3, rng.integers(0, 4, n_env), a1)
        target = pos + moves[drive]
        off = (target < 0).any(1) | (target >= canvas).any(1)  # off the canvas: a wall too
        target = np.where(off[:, None], pos, target)
        hit = off | grid[np.arange(n_env), target[:, 0], target[:, 1]]
        moved = active & ~hit
        pos = np.where(moved[:, None], target, pos)
        reset = active & (hit | (pos == goals).all(1))
        if reset.any():
            g2, e2, s2, q2, v2 = _offset_worlds(rng, n_env, canvas, 0.25, kind)
            grid[reset], extents[reset], pos[reset], goals[reset], seen[reset] = (
                g2[reset], e2[reset], s2[reset], q2[reset], v2[reset],
            )
    assert n_unreachable > 0
    # searches beyond the one per episode start: newly seen obstacles blocked plans
    assert int(numba.num_searches.sum()) > n_reset + 50
    for b in range(n_env):
        np.testing.assert_array_equal(wave.planning_grid(b).cpu().numpy(), numba.planning_grid(b))


def test_equals_numba_on_arbitrary_scans_and_teleports():
    # Readings need not come from any world: each beam reads one of its own cells' entry
    # distances (corner ties on the diagonals included) or max range, the robot jumps to a
    # random cell of a small box each step, so beams leave the box, meet outside cells
    # before or at their reading, and maps accumulate contradictions. Same maps, labels
    # and searches.
    rng = np.random.default_rng(3)
    n_env, canvas = 32, (12, 12)
    table = beam_table()
    entry = table.entry.numpy().astype(np.float64)
    n_valid = table.valid.numpy().sum(1)
    numba, wave = IncrementalPlanner(n_env, canvas), WavefrontPlanner(n_env, canvas)
    extents = np.zeros((n_env, 4), dtype=np.int64)
    goals = np.zeros((n_env, 2), dtype=np.int64)
    reset = np.ones(n_env, dtype=bool)
    n_marked = 0
    for step in range(60):
        for b in np.flatnonzero(reset):
            h, w = rng.integers(2, 9, size=2)
            r0, c0 = rng.integers(0, 12 - h + 1), rng.integers(0, 12 - w + 1)
            extents[b] = (r0, c0, h, w)
            goals[b] = (r0 + rng.integers(h), c0 + rng.integers(w))
        pos = extents[:, :2] + (rng.random((n_env, 2)) * extents[:, 2:]).astype(np.int64)
        pick = (rng.random((n_env, len(n_valid))) * (n_valid + 1)).astype(np.int64)
        drawn = entry[np.arange(len(n_valid)), np.minimum(pick, entry.shape[1] - 1)]
        scan = np.where(pick < n_valid, drawn, table.max_range).astype(np.float32)
        a1, ok1 = numba.observe(scan, pos, goals, extents, reset=reset)
        a2, ok2 = wave.observe(torch.as_tensor(scan), pos, goals, extents, reset=reset)
        np.testing.assert_array_equal(wave.occupancy.numpy(), numba.occupancy, f"step {step}")
        np.testing.assert_array_equal(a2.numpy(), a1, err_msg=f"step {step}")
        np.testing.assert_array_equal(ok2.numpy(), ok1, err_msg=f"step {step}")
        np.testing.assert_array_equal(wave.num_searches.numpy(), numba.num_searches)
        n_marked += int((numba.occupancy == 2).sum())
        reset = rng.random(n_env) < 0.1
    assert n_marked > 0 and not ok1.all()


def _drive_pair(name: str, n_env: int, steps: int, device: str, seed: int = 0):
    """The same env twice, numba planner on the CPU and torch planner on ``device``, under
    one 30%-random driver (drawn on the CPU)."""
    envs = [
        TransformedEnv(
            GridNavEnv(name, batch_size=[n_env], seed=seed, sampling="cycle", max_steps=60,
                       device=dev),
            AStarExpert(planner=planner),
        )
        for planner, dev in (("numba", "cpu"), ("torch", device))
    ]
    gen = torch.Generator().manual_seed(seed)
    tds = [env.reset() for env in envs]
    n_done = 0
    for step in range(steps):
        for key in ("expert_action", "expert_reachable"):
            assert torch.equal(tds[1][key].cpu(), tds[0][key]), (name, step, key)
        noise = torch.rand(n_env, generator=gen) < 0.3
        action = torch.where(noise, torch.randint(0, 4, (n_env,), generator=gen),
                             tds[0]["expert_action"])
        out = []
        for env, td in zip(envs, tds):
            td["action"] = action.to(env.device)
            stepped, td = env.step_and_maybe_reset(td)
            out.append(td)
        n_done += int(stepped["next", "done"].sum())
        tds = out
    assert tds[1]["expert_action"].device.type == device
    return envs, n_done


@pytest.mark.parametrize("device", _DEVICES)
@pytest.mark.parametrize(("name", "n_maps"), [("train", 80), ("interp", 100)])
def test_labels_equal_numba_on_every_map_under_a_noisy_driver(name, n_maps, device):
    # sampling="cycle" with B = number of maps: env i runs map i in every episode
    envs, n_done = _drive_pair(name, n_maps, steps=90, device=device)
    numba, wave = (env.transform.planner for env in envs)
    assert sorted(set(envs[1].base_env.map_index.tolist())) == list(range(n_maps))
    assert n_done > n_maps  # partial resets: most envs finished an episode, some several
    np.testing.assert_array_equal(wave.num_searches.cpu().numpy(), numba.num_searches)
    np.testing.assert_array_equal(wave.occupancy.cpu().numpy(), numba.occupancy)
    assert torch.equal(envs[1].transform.occupancy.cpu(), envs[0].transform.occupancy)
    assert isinstance(envs[1].transform.planning_grid(3), np.ndarray)


def test_planner_choice_and_errors():
    for planner in ("auto", "numba"):
        env = TransformedEnv(GridNavEnv("train", batch_size=[2]), AStarExpert(planner=planner))
        env.reset()
        assert isinstance(env.transform.planner, IncrementalPlanner)
    with pytest.raises(ValueError, match=r"planner must be one of \('auto', 'numba', 'torch'\), got 'cuda'"):
        AStarExpert(planner="cuda")
    with pytest.raises(ValueError, match="batch_size must be a positive int, got 0"):
        WavefrontPlanner(0, (5, 5))
    with pytest.raises(ValueError, match="device must be a torch device"):
        WavefrontPlanner(1, (5, 5), device="nowhere")
    grid = torch.ones(2, 6, 6, dtype=torch.bool)
    grid[:, 1:-1, 1:-1] = False
    pos, goal = torch.tensor([[1, 1], [4, 4]]), torch.tensor([[4, 4], [1, 1]])
    scan = lidar_scan(grid, pos)
    planner = WavefrontPlanner(2, (6, 6))
    with pytest.raises(ValueError, match="reset must be True"):
        planner.observe(scan, pos, goal)
    with pytest.raises(ValueError, match=r"lidar must have shape \[2, 144\], got \(2, 3\)"):
        planner.observe(scan[:, :3], pos, goal, reset=[True, True])
    with pytest.raises(ValueError, match="goal must lie inside each env's map extent"):
        planner.observe(scan, pos, goal, torch.tensor([[0, 0, 6, 6], [0, 0, 1, 1]]),
                        reset=[True, True])
    a, _ = planner.observe(scan, pos, goal, reset=[True, True])
    assert a.tolist() == [0, 2]
    # a position outside its map: that env keeps its label, the other one is updated
    with pytest.raises(ValueError, match=r"position must lie inside .* got \[\[9, 9\]\]"):
        planner.observe(scan, torch.tensor([[9, 9], [3, 4]]))
    assert planner.action.tolist() == [0, 2]


class _NoHostCopies(TorchFunctionMode):
    """Fails on any copy of tensor data to the host (scalar syncs are allowed)."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        if name in ("cpu", "numpy", "tolist"):
            raise AssertionError(f"host copy in the step path: Tensor.{name}")
        if name == "to" and any(
            isinstance(a, (str, torch.device)) and torch.device(a).type == "cpu"
            for a in (*args[1:], *(kwargs or {}).values())
        ) and args[0].device.type != "cpu":
            raise AssertionError("host copy in the step path: Tensor.to('cpu')")
        return func(*args, **(kwargs or {}))


def _device_pipeline(device: str):
    """Env + lidar + expert (torch planner) + DNC policy, DAgger-like driver, on ``device``:
    every leaf stays on the device, no host copy happens, and the labels equal the numba
    planner's on host copies of the same observations."""
    torch.manual_seed(0)
    n_env = 32
    policy = make_policy("dnc").to(device)
    env = TransformedEnv(
        GridNavEnv("train", batch_size=[n_env], seed=0, device=device, max_steps=40),
        Compose(AStarExpert(planner="torch"), policy.make_tensordict_primer()),
    )
    numba = IncrementalPlanner(n_env, env.base_env.canvas_shape)
    shapes = torch.tensor([m.shape for m in env.base_env.maps])
    gen = torch.Generator(device=device).manual_seed(0)

    def check(td: TensorDictBase, reset) -> None:
        for key, value in td.items(True, True):
            assert value.device == torch.device(device), key
        extent = torch.cat([torch.zeros(n_env, 2, dtype=torch.int64),
                            shapes[env.base_env.map_index.cpu()]], -1)
        a, ok = numba.observe(td["lidar"].cpu(), td["position"].cpu(), td["goal"].cpu(),
                              extent, reset=reset)
        assert td["expert_action"].cpu().numpy().tolist() == a.tolist()
        assert td["expert_reachable"].cpu().squeeze(-1).numpy().tolist() == ok.tolist()

    td = env.reset()
    check(td, np.ones(n_env, dtype=bool))
    n_done = 0
    for _ in range(30):
        with _NoHostCopies(), torch.no_grad():
            td = policy(td)
            noise = torch.rand(n_env, generator=gen, device=device) < 0.3
            td["action"] = torch.where(noise, td["action"], td["expert_action"])
            stepped, td = env.step_and_maybe_reset(td)
        done = stepped["next", "done"].squeeze(-1).cpu().numpy()
        n_done += int(done.sum())
        check(td, done)
    assert n_done > 0  # partial resets happened on the device path too
    planner = env.transform[0].planner
    assert isinstance(planner, WavefrontPlanner) and planner.device == torch.device(device)
    np.testing.assert_array_equal(planner.num_searches.cpu().numpy(), numba.num_searches)


def test_device_path_on_cpu_has_no_host_copies(monkeypatch):
    # the DNC's compiled CPU kernel works on numpy views; CUDA runs its tensor-op path,
    # so the CPU run takes that path too and stands for the CUDA one
    monkeypatch.setattr(memory_module._memory_kernel, "supports", lambda xi, state: False)
    _device_pipeline("cpu")


def test_host_copy_guard_catches_the_numba_path():
    env = TransformedEnv(GridNavEnv("train", batch_size=[2], seed=0), AStarExpert(planner="numba"))
    td = env.reset()
    td["action"] = td["expert_action"]
    with _NoHostCopies(), pytest.raises(AssertionError, match="host copy in the step path"):
        env.step(td)


@_CUDA
def test_device_path_on_cuda_has_no_host_copies():
    _device_pipeline("cuda")


@_CUDA
def test_auto_picks_the_torch_planner_on_cuda_and_agrees_with_numba():
    env = TransformedEnv(GridNavEnv("train", batch_size=[4], device="cuda"), AStarExpert())
    env.reset()
    assert isinstance(env.transform.planner, WavefrontPlanner)
    rng = np.random.default_rng(2)
    n_env, canvas = 16, (14, 16)
    _, extents, pos, goals, seen = _offset_worlds(rng, n_env, canvas, 0.25, "beyond")
    numba, wave = IncrementalPlanner(n_env, canvas), WavefrontPlanner(n_env, canvas, device="cuda")
    scan = lidar_scan(torch.as_tensor(seen), torch.as_tensor(pos))
    a1, ok1 = numba.observe(scan, pos, goals, extents, reset=np.ones(n_env, dtype=bool))
    a2, ok2 = wave.observe(scan.cuda(), pos, goals, extents, reset=np.ones(n_env, dtype=bool))
    assert a2.device.type == "cuda"
    np.testing.assert_array_equal(a2.cpu().numpy(), a1)
    np.testing.assert_array_equal(ok2.cpu().numpy(), ok1)


@pytest.mark.parametrize(
    ("args", "kwargs", "message"),
    [
        ((0, (6, 7)), {}, "batch_size must be a positive int, got 0"),
        ((True, (6, 7)), {}, "batch_size must be a positive int, got True"),
        ((2, (6,)), {}, r"canvas_shape must be a pair \(H, W\), got \(6,\)"),
        ((2, (0, 7)), {}, r"canvas_shape must be positive, got \(0, 7\)"),
    ],
)
def test_both_planners_refuse_the_same_construction(args, kwargs, message):
    for cls in (IncrementalPlanner, WavefrontPlanner):
        with pytest.raises(ValueError, match=f"^{message}$"):
            cls(*args, **kwargs)


def test_both_planners_refuse_the_same_observation_shapes():
    lidar, pos = torch.full((2, 144), 5.0), torch.tensor([[1, 1], [2, 2]])
    goal = torch.tensor([[3, 3], [4, 4]])
    cases = [
        ((lidar[:, :3], pos), {}, r"lidar must have shape \[2, 144\], got \(2, 3\)"),
        ((lidar, pos[:1]), {}, r"position must have shape \[2, 2\], got \(1, 2\)"),
        ((lidar, pos, goal), {"reset": [True]}, r"reset must have 2 entries, got \(1,\)"),
        ((lidar, pos, goal), {"reset": [True, True], "active": [True] * 3},
         r"active must have 2 entries, got \(3,\)"),
    ]
    for cls in (IncrementalPlanner, WavefrontPlanner):
        for args, kwargs, message in cases:
            with pytest.raises(ValueError, match=f"^{message}$"):
                cls(2, (6, 7)).observe(*args, **kwargs)
