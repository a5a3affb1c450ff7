"""Tests of memnav_rl.experts.se2_lattice: the hybrid-A* expert over the SE(2) primitives labels
what the env then executes, its exact search is the shortest (against a brute force over
primitive sequences), it reaches the goal, and it replans only when it must."""

import math

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from memnav_rl.envs import MapSpec, map_set
from memnav_rl.envs.se2 import SE2NavEnv, disc_collides, unicycle_step
from memnav_rl.experts.occupancy import OCCUPIED
from memnav_rl.experts.se2_expert import SE2ExpertPolicy
from memnav_rl.experts.se2_lattice import SE2LatticeExpert, lattice_plan

_PRIMS = SE2NavEnv([MapSpec("cul_de_sac", 2, 0)], action="primitives").primitives
_EXACT = {"xy_resolution": 1e-6, "heading_resolution": 1e-6}


# ------------------------------------------------------------------ an independent brute force
def _steps(grid, poses, dt=0.5, radius=0.25, n_sub=10):
    """Every primitive from every pose ``[N, 3]``, stepped and checked as the env does (the
    arc points at k / n_sub of the step, the disc test on the true grid): the end poses
    ``[N * P, 3]``, which primitive, and whether the step collides."""
    vw = _PRIMS.to(torch.float64)
    p = vw.shape[0]
    start = poses.repeat_interleave(p, 0)
    v, w = vw[:, 0].repeat(poses.shape[0]), vw[:, 1].repeat(poses.shape[0])
    pts = torch.stack([unicycle_step(start, v, w, dt * k / n_sub)[:, :2]
                       for k in range(1, n_sub + 1)], 1)
    hit = disc_collides(grid.expand(pts.shape[0], *grid.shape), pts, radius).any(1)
    return unicycle_step(start, v, w, dt), torch.arange(p).repeat(poses.shape[0]), hit


def _reaches_within(grid, pose, goal, budget, goal_radius=0.5):
    """Whether some sequence of at most ``budget`` primitives reaches the goal without a
    collision: breadth-first over all sequences (equal poses merged), pruning only poses
    farther from the goal than the steps left can cover (0.5 m each)."""
    gxy = torch.tensor([goal[1] + 0.5, goal[0] + 0.5], dtype=torch.float64)
    front = torch.as_tensor(pose, dtype=torch.float64).reshape(1, 3)
    for depth in range(1, budget + 1):
        nxt, _, hit = _steps(grid, front)
        nxt = nxt[~hit]
        d = torch.linalg.vector_norm(nxt[:, :2] - gxy, dim=1)
        if bool((d <= goal_radius).any()):
            return True
        nxt = nxt[d - goal_radius <= (budget - depth) * 0.5 + 1e-9]
        front = torch.unique(torch.round(nxt * 1e9), dim=0) / 1e9
    return False


def _replay(grid, pose, goal, prims):
    """Drive ``prims`` from ``pose`` as the env does; return (collided, reached at the end,
    reached earlier, the poses)."""
    gxy = torch.tensor([goal[1] + 0.5, goal[0] + 0.5], dtype=torch.float64)
    cur = torch.as_tensor(pose, dtype=torch.float64).reshape(1, 3)
    poses, early = [cur[0]], False
    at_goal = float(torch.linalg.vector_norm(cur[0, :2] - gxy)) <= 0.5
    for i, a in enumerate(prims.tolist()):
        nxt, _, hit = _steps(grid, cur)
        if bool(hit[a]):
            return True, False, early, poses
        cur = nxt[a:a + 1]
        poses.append(cur[0])
        at_goal = float(torch.linalg.vector_norm(cur[0, :2] - gxy)) <= 0.5
        early |= at_goal and i < len(prims) - 1
    return False, at_goal, early, torch.stack(poses)


def _room():
    g = torch.zeros(6, 8, dtype=torch.bool)
    g[0] = g[-1] = True
    g[:, 0] = g[:, -1] = True
    g[2:4, 3:5] = True
    return g


_CASES = [  # (grid, pose, goal): around a block, out of a small cul-de-sac, odd headings
    (_room(), (1.5, 2.5, 0.0), (2, 6)),
    (_room(), (1.5, 1.5, math.pi / 2), (4, 6)),
    (_room(), (2.5, 4.5, -math.pi / 2), (1, 5)),
    (_room(), (2.27, 1.34, -0.795), (2, 6)),
    (_room(), (6.3, 2.52, 2.175), (4, 2)),
    (torch.as_tensor(MapSpec("cul_de_sac", 2, 0).build()[0]), (6.51, 2.54, 0.745), (3, 9)),
    (torch.as_tensor(MapSpec("parallel_walls", 2, 0).build()[0]), (3.5, 4.5, 0.3), (4, 9)),
    (torch.as_tensor(MapSpec("parallel_walls", 2, 90).build()[0]), (4.64, 4.47, 1.1), (12, 5)),
]


@pytest.mark.parametrize("case", range(len(_CASES)))
def test_exact_search_is_the_shortest_primitive_sequence(case):
    """On a fully known map, with bins finer than the lattice (exact A*), the plan reaches
    the goal when the env drives it, first at its last step, and no sequence of fewer
    primitives does (brute force)."""
    grid, pose, goal = _CASES[case]
    prims, poses = lattice_plan(grid, torch.tensor(pose, dtype=torch.float64), goal, _PRIMS, **_EXACT)
    collided, reached, early, driven = _replay(grid, pose, goal, prims)
    assert not collided and reached and not early
    assert torch.allclose(driven, poses, atol=1e-9)  # the plan's poses are the env's
    assert _reaches_within(grid, pose, goal, len(prims))
    assert not _reaches_within(grid, pose, goal, len(prims) - 1)


@pytest.mark.parametrize("case", range(len(_CASES)))
def test_default_bins_give_a_valid_plan_as_short_as_the_exact_one_here(case):
    """The default coarse bins (hybrid A*) guarantee a valid plan, not a shortest one; on
    these cases their plan is as short as the exact search's (pinned: a change that makes
    them longer here shows)."""
    grid, pose, goal = _CASES[case]
    prims, _ = lattice_plan(grid, torch.tensor(pose, dtype=torch.float64), goal, _PRIMS)
    exact, _ = lattice_plan(grid, torch.tensor(pose, dtype=torch.float64), goal, _PRIMS, **_EXACT)
    collided, reached, early, _ = _replay(grid, pose, goal, prims)
    assert not collided and reached and not early
    assert len(prims) == len(exact)


def test_lattice_plan_reports_an_unreachable_goal_and_a_goal_already_reached():
    g = _room()
    g[:, 4] = True  # a wall across the room
    assert lattice_plan(g, torch.tensor([1.5, 1.5, 0.0]), (1, 6), _PRIMS) is None
    prims, poses = lattice_plan(g, torch.tensor([1.5, 1.5, 0.0]), (1, 1), _PRIMS)
    assert prims.tolist() == [] and poses.tolist() == [[1.5, 1.5, 0.0]]


# ------------------------------------------------------------------ the Transform
def _env(maps, max_steps=400, **kwargs):
    return TransformedEnv(
        SE2NavEnv(maps, batch_size=[len(maps)], sampling="cycle", seed=0, max_steps=max_steps,
                  action="primitives"),
        SE2LatticeExpert(**kwargs),
    )


def _outcome(td):
    done = td["next", "done"].squeeze(-1)
    first = done.float().argmax(-1)
    reward = td["next", "reward"].squeeze(-1).gather(1, first[:, None]).squeeze(-1)
    return torch.where(done.any(-1), reward, 0.0), first + 1


def test_when_it_drives_the_env_executes_exactly_its_plan():
    """Step by step: the action is the label, the label is the plan's first primitive, the
    env's next pose is the plan's next pose, and without a search the plan moves on by one."""
    maps = [MapSpec("cul_de_sac", 6, 0), MapSpec("parallel_walls", 4, 90),
            MapSpec("cul_de_sac", 10, 180)]
    env = _env(maps)
    expert = env.transform
    td = env.reset()
    live = torch.ones(len(maps), dtype=torch.bool)
    prims_table = env.base_env.primitives
    checked = 0
    for _ in range(150):
        plans = [expert.plan(b) for b in range(len(maps))]
        searches = expert.num_searches.clone()
        for b in range(len(maps)):
            if live[b]:
                assert plans[b][0][0].item() == td["expert_primitive"][b].item()
        assert torch.equal(td["expert_action"][live], prims_table[td["expert_primitive"][live]])
        td["action"] = td["expert_primitive"].clone()
        td = env.step(td)
        nxt = td["next"]
        pose = env.base_env.pose
        for b in range(len(maps)):
            if not live[b]:
                continue
            gap = pose[b] - plans[b][1][1]
            gap[2] = torch.remainder(gap[2] + math.pi, 2 * math.pi) - math.pi
            assert gap.abs().max().item() < 1e-5
            if nxt["done"][b].item():
                live[b] = False
                assert nxt["reward"][b].item() == 1.0
                continue
            if expert.num_searches[b] == searches[b]:
                rest = expert.plan(b)
                assert torch.equal(rest[0], plans[b][0][1:])
                checked += 1
        if not live.any():
            break
        td = td["next"]
    assert not live.any() and checked > 50


@pytest.mark.parametrize("name,lengths,max_steps", [
    ("train", (2, 8, 14, 20), 400),
    ("interp", (3, 11, 19), 400),
    ("extrap", (20,), 1000),
])
def test_it_reaches_the_goal_on_train_interp_and_extrap_maps(name, lengths, max_steps):
    maps = [m for m in map_set(name) if m.length in lengths and m.orientation in (0, 270)]
    env = _env(maps, max_steps=max_steps)
    td = env.rollout(max_steps, SE2ExpertPolicy("primitives"), break_when_any_done=False,
                     break_when_all_done=True)
    outcome, _ = _outcome(td)
    assert outcome.tolist() == [1.0] * len(maps)
    assert bool((td["action"] == td["expert_primitive"]).all())


def test_replans_are_counted_and_happen_only_when_needed():
    """Parallel walls: the first plan goes straight through and nothing blocks it (no
    replan). A cul-de-sac: the closed end, once seen, blocks the plan (at least one).
    Another driver: every step whose action is not the label leaves the plan."""
    env = _env([MapSpec("parallel_walls", 8, 0), MapSpec("cul_de_sac", 8, 0)])
    td = env.rollout(200, SE2ExpertPolicy("primitives"), break_when_any_done=False,
                     break_when_all_done=True)
    outcome, _ = _outcome(td)
    assert outcome.tolist() == [1.0, 1.0]
    assert env.transform.num_replans.tolist()[0] == 0
    assert env.transform.num_replans.tolist()[1] >= 1
    assert env.transform.num_searches.tolist() == [1 + r for r in env.transform.num_replans.tolist()]

    env = _env([MapSpec("parallel_walls", 8, 0)])
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    before = int(env.transform.num_replans[0])
    off = 0
    for _ in range(20):
        label = td["expert_primitive"].clone()
        td["action"] = torch.where(torch.rand(1, generator=gen) < 0.5, label,
                                   torch.randint(0, 7, (1,), generator=gen))
        off += int(td["action"][0] != label[0])
        searches = int(env.transform.num_searches[0])
        td = env.step(td)
        if td["next", "done"][0].item():
            break
        if td["action"][0] != label[0]:
            assert int(env.transform.num_searches[0]) == searches + 1
        td = td["next"]
    assert off > 0 and int(env.transform.num_replans[0]) - before >= off


def test_its_map_agrees_with_the_true_map_and_specs_hold():
    env = _env([MapSpec("cul_de_sac", 4, 0), MapSpec("parallel_walls", 6, 90)])
    check_env_specs(env, seed=0)
    env.rollout(60, SE2ExpertPolicy("primitives"), break_when_any_done=False)
    occ = env.transform.occupancy.numpy()
    assert ((occ == OCCUPIED) <= env.base_env.grid.numpy()).all()


def test_bad_input_is_refused_with_a_clear_error():
    with pytest.raises(ValueError, match="xy_resolution"):
        SE2LatticeExpert(xy_resolution=0)
    with pytest.raises(ValueError, match="heading_resolution"):
        SE2LatticeExpert(heading_resolution=-1.0)
    with pytest.raises(ValueError, match="plan_tolerance"):
        SE2LatticeExpert(plan_tolerance=float("nan"))
    with pytest.raises(ValueError, match="plan_capacity"):
        SE2LatticeExpert(plan_capacity=0)
    with pytest.raises(ValueError, match="threads"):
        SE2LatticeExpert(threads=0)
    with pytest.raises(RuntimeError, match="append it"):
        SE2LatticeExpert()(env_td := SE2NavEnv([MapSpec("cul_de_sac", 2, 0)]).reset())
    with pytest.raises(RuntimeError, match="reset its env"):
        SE2LatticeExpert().num_searches  # noqa: B018
    env = _env([MapSpec("cul_de_sac", 2, 0)])
    env.reset()
    with pytest.raises(ValueError, match="index"):
        env.transform.plan(1)
    with pytest.raises(ValueError, match="occupied"):
        lattice_plan(torch.zeros(3, 3), torch.tensor([1.5, 1.5, 0.0]), (1, 1), _PRIMS)
    with pytest.raises(ValueError, match="pose"):
        lattice_plan(_room(), torch.tensor([9.5, 1.5, 0.0]), (1, 1), _PRIMS)
    with pytest.raises(ValueError, match="goal"):
        lattice_plan(_room(), torch.tensor([1.5, 1.5, 0.0]), (7, 1), _PRIMS)
    assert env_td is not None


def test_plans_longer_than_the_buffer_are_searched_again_when_they_run_out():
    env = _env([MapSpec("parallel_walls", 10, 0)], plan_capacity=4)
    td = env.rollout(200, SE2ExpertPolicy("primitives"), break_when_any_done=False,
                     break_when_all_done=True)
    outcome, steps = _outcome(td)
    assert outcome.tolist() == [1.0]
    # the straight plan is never blocked: one search per 4 steps, the first at the reset
    assert int(env.transform.num_searches[0]) == math.ceil(int(steps[0]) / 4)


def test_continuous_labels_drive_the_same_path_as_the_primitive_labels():
    """``"expert_action"`` is the planned primitive's ``(v, ω)``: a continuous-action env
    driven by it follows the primitive-driven path, step for step."""
    maps = [MapSpec("cul_de_sac", 6, 90), MapSpec("parallel_walls", 6, 0)]
    poses = {}
    for action in ("primitives", "continuous"):
        env = TransformedEnv(
            SE2NavEnv(maps, batch_size=[2], sampling="cycle", seed=0, action=action),
            SE2LatticeExpert(),
        )
        td = env.rollout(150, SE2ExpertPolicy(action), break_when_any_done=False,
                         break_when_all_done=True)
        outcome, steps = _outcome(td)
        assert outcome.tolist() == [1.0, 1.0]
        # after its goal an env goes on stepping by the at-goal label: compare up to it
        poses[action] = [td["next", "pose"][b, : steps[b]] for b in range(2)]
        # every reachable label, the at-goal ones included, is its primitive's (v, omega):
        # never a stop that no primitive makes
        reach = td["next", "expert_reachable"].squeeze(-1)
        table = env.base_env.primitives
        assert torch.equal(td["next", "expert_action"][reach],
                           table[td["next", "expert_primitive"][reach]])
    # the continuous env clamps |ω| to w_max, which the float32 w_max primitives exceed by
    # 4e-8 rad/s: the paths agree to float32 rounding, not bit for bit
    for b in range(2):
        assert poses["primitives"][b].shape == poses["continuous"][b].shape
        assert torch.allclose(poses["primitives"][b], poses["continuous"][b], atol=1e-5)


def test_a_search_that_outgrows_the_node_pool_grows_it_and_gives_the_same_labels():
    from memnav_rl.experts.se2_lattice import _Pool

    maps = [MapSpec("parallel_walls", 4, 0), MapSpec("cul_de_sac", 8, 0)]
    runs = []
    for tiny in (False, True):
        env = _env(maps)
        td = env.reset()
        if tiny:  # start again from a 4-node pool: every search outgrows it
            st = env.transform._state
            h, w = (int(v) for v in st["shapes"].max(0))
            st["pools"] = [_Pool(st["lattice"], h, w, capacity=4)]
            st["memo"].clear()  # so that the second reset searches again, with that pool
            td = env.reset()
        labels = []
        for _ in range(120):
            labels.append(td["expert_primitive"].clone())
            td["action"] = td["expert_primitive"]
            td = env.step(td)["next"]
            if td["done"].all():
                break
        runs.append((torch.stack(labels), env.transform.num_searches.clone()))
        if tiny:
            assert env.transform._state["pools"][0].capacity > 4
    assert torch.equal(runs[0][0], runs[1][0])
    assert runs[1][1].tolist() == [1 + s for s in runs[0][1].tolist()]  # one more reset


def _wander(env, td, steps: int, share: float, seed: int) -> torch.Tensor:
    """Drive ``steps`` steps by the expert's label, a random primitive instead on ``share``
    of the env steps (seeded); return the labels ``[steps, B]``."""
    g = torch.Generator().manual_seed(seed)
    n, labels = env.batch_size[0], []
    for _ in range(steps):
        labels.append(td["expert_primitive"].clone())
        wander = torch.rand(n, generator=g) < share
        td["action"] = torch.where(wander, torch.randint(7, (n,), generator=g),
                                   td["expert_primitive"])
        _, td = env.step_and_maybe_reset(td)
    return torch.stack(labels)


def test_threads_give_the_labels_of_one_thread_env_for_env():
    """Chunks of the batch shared out among 3 threads, each with its own pool (from 4 nodes,
    so a thread's first search outgrows it), label as one thread does, step for step, while the
    driver leaves the plan often (a random primitive on 30 % of the steps: replans)."""
    from memnav_rl.experts.se2_lattice import _Pool

    maps = map_set("train")[::2]  # 40 maps: 5 chunks of 8 for 3 threads
    runs = []
    for threads in (1, 3):
        env = _env(maps, max_steps=60, threads=threads)
        td = env.reset()
        if threads > 1:
            st = env.transform._state
            h, w = (int(v) for v in st["shapes"].max(0))
            st["pools"] = [_Pool(st["lattice"], h, w, capacity=4) for _ in range(threads)]
            st["memo"].clear()
            td = env.reset()
        labels = _wander(env, td, 80, 0.3, seed=0)
        runs.append((labels, env.transform.num_searches.clone(),
                     env.transform.num_replans.clone()))
        if threads > 1:
            # which thread takes which chunk is up to the scheduler: some pool grew
            assert any(p.capacity > 4 for p in env.transform._state["pools"])
    assert int(runs[0][2].sum()) > 40  # the driver did leave the plans
    assert torch.equal(runs[0][0], runs[1][0])
    assert runs[1][1].tolist() == [1 + s for s in runs[0][1].tolist()]  # one more reset
    assert torch.equal(runs[0][2], runs[1][2])


def test_a_search_with_an_earlier_search_s_inputs_takes_its_result_and_labels_the_same(
    monkeypatch,
):
    """Starts facing the goal repeat each map's first scan and pose, and the expert's own
    steps repeat its replans: those searches take the earlier result (known map, pose, goal
    and extent fix it), and every label is the one a search gives (the reference keeps no
    results: ``_MEMO_SIZE`` 0)."""
    from memnav_rl.experts import se2_lattice

    maps = [MapSpec("cul_de_sac", 6, 0), MapSpec("parallel_walls", 4, 90),
            MapSpec("cul_de_sac", 10, 180)]
    runs = {}
    for memo in (True, False):
        if not memo:
            monkeypatch.setattr(se2_lattice, "_MEMO_SIZE", 0)
        env = _env(maps, max_steps=25)  # time-outs: a new episode every 25 steps at most
        labels = _wander(env, env.reset(), 100, 0.2, seed=1)
        t = env.transform
        runs[memo] = (labels, t.num_searches, t.num_reused_plans, t.num_replans)
    labels, searches, reused, replans = runs[True]
    assert torch.equal(labels, runs[False][0])
    assert (runs[False][2] == 0).all()
    assert (reused >= 3).all()  # at least 4 episodes per env, the first one searched
    assert torch.equal(searches + reused, runs[False][1])
    assert (replans <= runs[False][3]).all()


def test_a_search_that_found_no_path_is_remembered_and_given_as_no_path():
    """The memo keeps a failed search too: an env whose next search has the same inputs
    gets no plan, the failure at its pose, and no search runs."""
    from memnav_rl.experts import se2_lattice

    env = _env([MapSpec("cul_de_sac", 4, 0), MapSpec("cul_de_sac", 4, 0)])
    env.reset()
    t = env.transform
    st = t._state
    pose = np.array([[1.5, 2.5, 0.0], [1.5, 2.5, 0.0]])
    st["has_plan"][0], st["failed"][0] = False, True  # env 0's search found no path
    t._remember_plans(np.array([0]), [t._search_key(0, pose)])
    assert st["memo"][t._search_key(0, pose)] == se2_lattice._NO_PLAN
    st["occ"][1] = st["occ"][0]
    st["pending"][:] = [False, True]
    st["has_plan"][1], st["failed"][1], st["failed_pose"][1] = True, False, 0.0
    reused = t.num_reused_plans.clone()
    left, keys = t._reuse_plans(pose)
    assert left.tolist() == [] and keys == []
    assert not st["has_plan"][1] and st["failed"][1]
    assert st["failed_pose"][1].tolist() == [1.5, 2.5, 0.0]
    assert (t.num_reused_plans - reused).tolist() == [0, 1]


def test_a_plan_used_up_outside_the_goal_is_searched_again_not_labelled_stop():
    """A used-up plan whose last pose the robot matches within the plan tolerance, but
    outside the goal (a continuous driver's pose off the plan's by rounding): the expert
    searches again and labels a move, where the at-goal label (0, 0) would stop the robot
    there until the episode times out."""
    env = TransformedEnv(
        SE2NavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[1], sampling="cycle", seed=0,
                  action="continuous"),
        SE2LatticeExpert(),
    )
    expert = env.transform
    td = env.reset()
    st = expert._state
    start = env.base_env.pose[0].double().numpy()
    # the plan "used up" where the robot stands, far from the goal
    st["plan_len"][0], st["plan_idx"][0], st["plan_full"][0] = 0, 0, True
    st["plan_pose"][0, 0] = start
    sought = int(expert.num_searches[0]) + int(expert.num_reused_plans[0])
    td["action"] = torch.zeros(1, 2)  # stand still: the pose stays the plan's last pose
    nxt = env.step(td)["next"]
    assert torch.equal(env.base_env.pose[0].double(), torch.as_tensor(start))
    # searched again (here the memo answers: the reset's search had the same inputs)
    assert int(expert.num_searches[0]) + int(expert.num_reused_plans[0]) == sought + 1
    assert bool(nxt["expert_reachable"].all())
    primitives = env.base_env.primitives
    assert torch.equal(nxt["expert_action"][0], primitives[nxt["expert_primitive"][0]])
    assert float(nxt["expert_action"][0].abs().sum()) > 0  # a move, not the stop label
