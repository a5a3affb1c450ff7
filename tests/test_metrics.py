"""Tests of memnav_rl.evaluation.metrics: evaluate() and EvalResult (paper §VII, Tables III-IV)."""

import math

import numpy as np
import pytest
import torch
from reference import bfs_length, toward_goal_action
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memnav_rl.envs import MAX_RANGE, MapSpec
from memnav_rl.evaluation.eval_sets import extrapolation_set, interpolation_set
from memnav_rl.evaluation.metrics import evaluate
from memnav_rl.evaluation.results import EPISODE_FIELDS, EvalResult
from memnav_rl.experts import ExpertPolicy

# (d_row, d_col) of the actions: down, right, up, left.
DELTAS = ((1, 0), (0, 1), (-1, 0), (0, -1))




def toward_goal_policy() -> TensorDictModule:
    return TensorDictModule(toward_goal_action, in_keys=["position", "goal"], out_keys=["action"])


def random_policy(seed: int = 0) -> TensorDictModule:
    gen = torch.Generator().manual_seed(seed)

    def act(observation: torch.Tensor) -> torch.Tensor:
        return torch.randint(0, 4, observation.shape[:1], generator=gen)

    return TensorDictModule(act, in_keys=["observation"], out_keys=["action"])


# ------------------------------------------------------------------ the expert itself


def _assert_perfect(result: EvalResult) -> None:
    for e in result.episodes:
        assert e["success"] and not e["collision"] and not e["truncated"], e
        assert e["class_accuracy"] == 1.0
        assert e["astar_ratio"] == 1.0
        assert e["steps"] == e["expert_steps"]
    for row in result.table():
        assert row["success_pct"] == 100.0
        assert row["class_acc_pct"] == 100.0
        assert row["astar_ratio"] == 1.0


def test_expert_is_perfect_on_the_full_interpolation_set():
    ts = interpolation_set()
    result = evaluate(ExpertPolicy(), ts.maps, ts.max_steps)
    assert len(result) == 100
    _assert_perfect(result)
    assert [r["map_type"] for r in result.table()] == ["Parallel Walls", "Cul-de-sac"]


def test_expert_is_perfect_on_the_full_extrapolation_set():
    ts = extrapolation_set()
    result = evaluate(ExpertPolicy(), ts.maps, ts.max_steps)
    assert len(result) == 202
    assert max(e["length"] for e in result.episodes) == 120
    _assert_perfect(result)
    # The expert's path on a cul-de-sac enters the U, sees the closed end, comes back out
    # and goes around: longer than the shortest path on the known map; on parallel walls
    # it is the straight shortest path. Checked against breadth-first search on a subset.
    for spec, e in zip(ts.maps, result.episodes):
        if spec.length not in (20, 61, 120):
            continue
        grid, start, goal = spec.build()
        shortest = bfs_length(grid, start, goal)
        if spec.kind == "parallel_walls":
            assert e["expert_steps"] == shortest
        else:
            assert e["expert_steps"] > shortest + spec.length


# ------------------------------------------------------------------ hand-computed policy

HAND_MAPS = [
    MapSpec("parallel_walls", 3, 0),
    MapSpec("cul_de_sac", 7, 180),
    MapSpec("parallel_walls", 5, 90),
    MapSpec("cul_de_sac", 9, 270),
]


def _hand_expected(spec: MapSpec, max_steps: int) -> dict:
    """What the toward-goal policy must score, worked out from the map geometry.

    Start and goal lie on the corridor axis. On parallel walls the straight line is free:
    the policy walks start_offset + length + goal_offset - 1 cells to the goal, and the
    expert (unknown = free, the straight line is the only Manhattan-shortest path) labels
    every step "toward the goal" and drives the same path. On a cul-de-sac the policy walks
    into the closing wall: start_offset + length moves, the last one a collision. The
    expert sees the closing wall once a beam enters it closer than MAX_RANGE (5 m), i.e.
    at d <= 5 cells from the wall (entry at d - 0.5 m); before that (d >= 6) its label is
    "toward the goal", after it the way back out.
    """
    if spec.kind == "parallel_walls":
        n = spec.start_offset + spec.length + spec.goal_offset - 1
        if n <= max_steps:
            return dict(
                success=True,
                collision=False,
                truncated=False,
                steps=n,
                agree=n,
                expert_steps=n,
                ratio=1.0,
            )
        return dict(
            success=False,
            collision=False,
            truncated=True,
            steps=max_steps,
            agree=max_steps,
            ratio=math.nan,
        )
    d0 = spec.start_offset + spec.length  # cells from the start to the closing wall
    seen_within = math.ceil(MAX_RANGE + 0.5) - 1  # largest d with d - 0.5 < 5: 5
    steps = min(d0, max_steps)
    distances = range(d0, d0 - steps, -1)  # d before each move
    agree = sum(d > seen_within for d in distances)
    return dict(
        success=False,
        collision=d0 <= max_steps,
        truncated=d0 > max_steps,
        steps=steps,
        agree=agree,
        ratio=math.nan,
    )


@pytest.mark.parametrize("max_steps", [200, 6])
def test_toward_goal_policy_matches_hand_computation(max_steps):
    result = evaluate(toward_goal_policy(), HAND_MAPS, max_steps)
    # By hand for the default geometry (start_offset = goal_offset = 3):
    # parallel walls L=3: 8 steps, L=5: 10 steps; cul-de-sac L=7: 10 moves, 5 agreeing;
    # L=9: 12 moves, 7 agreeing. With max_steps = 6 all four are truncated.
    if max_steps == 200:
        assert [e["steps"] for e in result.episodes] == [8, 10, 10, 12]
        assert [e["agree_steps"] for e in result.episodes] == [8, 5, 10, 7]
    for spec, e in zip(HAND_MAPS, result.episodes):
        want = _hand_expected(spec, max_steps)
        assert (e["success"], e["collision"], e["truncated"]) == (
            want["success"],
            want["collision"],
            want["truncated"],
        ), spec
        assert e["steps"] == want["steps"], spec
        assert e["agree_steps"] == want["agree"], spec
        assert e["class_accuracy"] == pytest.approx(want["agree"] / want["steps"])
        if want["success"]:
            assert e["expert_steps"] == want["expert_steps"]
            assert e["astar_ratio"] == pytest.approx(want["ratio"])
        else:
            assert math.isnan(e["astar_ratio"])
        assert (e["kind"], e["length"], e["orientation"]) == (
            spec.kind,
            spec.length,
            spec.orientation,
        )
    # The trajectory is the straight line: each cell one step closer to the goal.
    for spec, traj, e in zip(HAND_MAPS, result.trajectories, result.episodes):
        assert len(traj.actions) == e["steps"] and len(traj.positions) == e["steps"] + 1
        _, start, _ = spec.build()
        assert tuple(traj.positions[0]) == start
        assert len(set(traj.actions.tolist())) == 1


def test_chunked_batches_give_the_same_rows():
    whole = evaluate(toward_goal_policy(), HAND_MAPS, 200)
    chunked = evaluate(toward_goal_policy(), HAND_MAPS, 200, batch_size=3)
    assert chunked.episodes == whole.episodes


class DetourPolicy(TensorDictModule):
    """Recurrent hand-written policy: toward the goal, but steps 5-6 of each episode go
    back (away from the goal); a step counter in its recurrent state ("counter", reset on
    "is_init") decides. A corrupted or leaked state shows up as a different path."""

    def __init__(self) -> None:
        def act(position, goal, counter, is_init):
            count = torch.where(is_init, torch.zeros_like(counter), counter)
            toward = toward_goal_action(position, goal)
            back = (toward + 2) % 4  # the opposite action
            detour = ((count == 4) | (count == 5)).squeeze(-1)
            return torch.where(detour, back, toward), count + 1

        super().__init__(
            act,
            in_keys=["position", "goal", "counter", "is_init"],
            out_keys=["action", ("next", "counter")],
        )

    def make_tensordict_primer(self):
        from torchrl.data import Unbounded
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer(counter=Unbounded(shape=(1,), dtype=torch.int64))


def test_recurrent_state_survives_batches_whose_episodes_end_at_different_times():
    # By hand: 4 moves toward the goal, 2 back, then toward the goal again = 4 extra steps.
    # Parallel walls: start_offset + length + goal_offset - 1 + 4 steps, success.
    # Cul-de-sac: start_offset + length + 4 moves, the last into the closing wall.
    maps = [*HAND_MAPS, MapSpec("parallel_walls", 15, 270), MapSpec("cul_de_sac", 19, 0)]
    result = evaluate(DetourPolicy(), maps, 200)
    want = [
        (s.start_offset + s.length + s.goal_offset - 1 + 4, True)
        if s.kind == "parallel_walls"
        else (s.start_offset + s.length + 4, False)
        for s in maps
    ]
    assert [(e["steps"], e["success"]) for e in result.episodes] == want
    assert len({n for n, _ in want}) >= 4  # episodes end at different steps
    # The A* ratio of a detour: on parallel walls the expert drives the straight n-step
    # path (n = start_offset + length + goal_offset - 1), the policy n + 4 steps, so the
    # ratio is (n + 4) / n > 1 ((8 + 4) / 8 for L = 3); NaN on the failed U's.
    for spec, e in zip(maps, result.episodes):
        if spec.kind == "parallel_walls":
            n = spec.start_offset + spec.length + spec.goal_offset - 1
            assert e["expert_steps"] == n
            assert e["astar_ratio"] == pytest.approx((n + 4) / n)
        else:
            assert math.isnan(e["astar_ratio"])
    pw = result.table()[0]
    assert pw["map_type"] == "Parallel Walls"
    assert pw["astar_ratio"] == pytest.approx(np.mean([12 / 8, 14 / 10, 24 / 20]))
    # One env at a time (no batch, nothing to compact) gives the same rows.
    alone = evaluate(DetourPolicy(), maps, 200, batch_size=1)
    assert alone.episodes == result.episodes


# ------------------------------------------------------------------ random and learned policies


def test_random_policy_scores_low_and_rows_are_consistent():
    maps = list(interpolation_set().maps[:24])
    result = evaluate(random_policy(0), maps, 200)
    rows = result.table()
    assert all(r["success_pct"] <= 20.0 for r in rows)
    mean_acc = np.mean([e["class_accuracy"] for e in result.episodes])
    assert 0.05 < mean_acc < 0.5  # chance is 1/4
    for e, traj in zip(result.episodes, result.trajectories):
        # Accuracy is counted over the policy's own steps only, until done.
        assert e["agree_steps"] == int((traj.actions == traj.expert_actions).sum())
        assert len(traj.actions) == e["steps"] >= 1
        assert e["success"] + e["collision"] + e["truncated"] == 1
        # Every move but a colliding last one follows the action.
        moves = traj.positions[1:] - traj.positions[:-1]
        ok = [tuple(m) == DELTAS[a] for m, a in zip(moves, traj.actions)]
        assert all(ok[:-1]) and (ok[-1] or e["collision"])


@pytest.mark.parametrize("arch", ["lstm", "dnc"])
def test_untrained_recurrent_policy_runs_greedy_and_deterministic(arch):
    from memnav_rl.modules import make_policy

    torch.manual_seed(0)
    policy = make_policy(arch)
    first = evaluate(policy, HAND_MAPS, 30)
    again = evaluate(policy, HAND_MAPS, 30)
    assert first.episodes == again.episodes  # greedy: no sampling
    for e in first.episodes:
        assert 1 <= e["steps"] <= 30
        assert 0.0 <= e["class_accuracy"] <= 1.0


# ------------------------------------------------------------------ errors


def test_policy_without_action_key_is_rejected():
    logits_only = TensorDictModule(
        lambda obs: torch.zeros(obs.shape[0], 4), in_keys=["observation"], out_keys=["logits"]
    )
    with pytest.raises(ValueError, match="'action'"):
        evaluate(logits_only, HAND_MAPS, 10)


def test_policy_reading_unknown_keys_is_rejected():
    needs_camera = TensorDictModule(
        lambda img: torch.zeros(img.shape[0], dtype=torch.long),
        in_keys=["camera"],
        out_keys=["action"],
    )
    with pytest.raises(ValueError, match="camera"):
        evaluate(needs_camera, HAND_MAPS, 10)


def test_int32_column_actions_are_accepted():
    # A [B, 1] int32 action is read as the [B] int64 the env's spec asks for.
    def act(position, goal):
        return toward_goal_action(position, goal).to(torch.int32).unsqueeze(-1)

    policy = TensorDictModule(act, in_keys=["position", "goal"], out_keys=["action"])
    assert (
        evaluate(policy, HAND_MAPS, 200).episodes
        == evaluate(toward_goal_policy(), HAND_MAPS, 200).episodes
    )


def test_policy_writing_bad_actions_is_rejected():
    floats = TensorDictModule(
        lambda obs: torch.zeros(obs.shape[0]), in_keys=["observation"], out_keys=["action"]
    )
    with pytest.raises(ValueError, match="integer"):
        evaluate(floats, HAND_MAPS, 10)
    out_of_range = TensorDictModule(
        lambda obs: torch.full((obs.shape[0],), 4), in_keys=["observation"], out_keys=["action"]
    )
    with pytest.raises(ValueError, match=r"0\.\.3"):
        evaluate(out_of_range, HAND_MAPS, 10)


@pytest.mark.parametrize(
    ("kwargs", "err", "match"),
    [
        (dict(maps=[]), ValueError, "maps"),
        (dict(maps="interp"), TypeError, "maps"),
        (dict(maps=[1, 2]), TypeError, "MapSpec"),
        (dict(maps={HAND_MAPS[0]}), TypeError, "maps must be a non-empty sequence"),
        (dict(max_steps=0), ValueError, "^max_steps must be an int >= 1, got 0"),
        (dict(max_steps=2.5), ValueError, "^max_steps must be"),
        (dict(max_steps=True), ValueError, "^max_steps must be"),
        (dict(batch_size=0), ValueError, "^batch_size must be None or an int >= 1, got 0"),
        (dict(seed=True), ValueError, "seed must be an int, got True"),
    ],
)
def test_invalid_arguments(kwargs, err, match):
    args = dict(policy=toward_goal_policy(), maps=HAND_MAPS, max_steps=10) | kwargs
    with pytest.raises(err, match=match):
        evaluate(**args)


def test_the_policy_check_and_the_action_check_say_what_is_wrong():
    """The policy's declared outputs are checked before any step, and a written action of
    the wrong shape or range is refused by evaluate itself (not later by the env)."""
    logits_only = TensorDictModule(
        lambda obs: torch.zeros(obs.shape[0], 4), in_keys=["observation"], out_keys=["logits"]
    )
    with pytest.raises(ValueError, match=r"its out_keys are \['logits'\]"):
        evaluate(logits_only, HAND_MAPS, 10)
    for value in (-1, 4):
        bad = TensorDictModule(lambda obs, v=value: torch.full((obs.shape[0],), v),
                               in_keys=["observation"], out_keys=["action"])
        with pytest.raises(ValueError, match=rf"policy's 'action' must lie in 0\.\.3, got \[{value}"):
            evaluate(bad, HAND_MAPS, 10)
    wide = TensorDictModule(lambda obs: torch.zeros(obs.shape[0], 2, dtype=torch.long),
                            in_keys=["observation"], out_keys=["action"])
    with pytest.raises(ValueError, match=r"integer tensor of shape \[4\].*shape \(4, 2\)"):
        evaluate(wide, HAND_MAPS, 10)


def test_a_plain_callable_is_a_policy():
    """A function ``td -> td`` (no in_keys / out_keys to check) is evaluated as the module."""

    def act(td):
        td.set("action", toward_goal_action(td.get("position"), td.get("goal")))
        return td

    assert evaluate(act, HAND_MAPS, 200).episodes == evaluate(toward_goal_policy(), HAND_MAPS, 200).episodes


def test_rows_results_and_trajectories_carry_every_field():
    """Every row holds the fields of EPISODE_FIELDS with the map's own values, the result
    its step limit and label, and each trajectory (also across chunks) its reachability."""
    result = evaluate(toward_goal_policy(), HAND_MAPS, 200, label="toward")
    assert (result.max_steps, result.label, len(result.trajectories)) == (200, "toward", 4)
    for i, (spec, e, tr) in enumerate(zip(HAND_MAPS, result.episodes, result.trajectories)):
        assert set(e) == {*EPISODE_FIELDS, "scored_steps"}  # not a CSV column (results.py)
        assert (e["index"], e["width"], e["expert_success"]) == (i, spec.width, True)
        assert e["scored_steps"] == e["steps"]  # a paper map: the expert always has a path
        assert tr.expert_reachable.dtype == bool and tr.expert_reachable.tolist() == [True] * e["steps"]
    chunked = evaluate(toward_goal_policy(), HAND_MAPS, 200, batch_size=3)
    for a, b in zip(result.trajectories, chunked.trajectories, strict=True):
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.expert_reachable, b.expert_reachable)


class _WalledGoal(MapSpec):
    """A paper map with a wall across it one cell before the goal: once the expert's scans
    show the whole wall it has no path, and those steps do not count."""

    def build_canonical(self):
        grid, start, goal = super().build_canonical()
        grid[:, goal[1] - 1] = True
        return grid, start, goal


def test_steps_without_an_expert_path_are_recorded_and_not_counted():
    maps = [_WalledGoal("parallel_walls", 4, 0), MapSpec("parallel_walls", 3, 0)]
    result = evaluate(ExpertPolicy(), maps, 60)
    walled, open_ = result.trajectories
    assert 0 < walled.expert_reachable.sum() < len(walled.actions)
    assert open_.expert_reachable.all()
    for e, tr in zip(result.episodes, result.trajectories):
        assert e["scored_steps"] == int(tr.expert_reachable.sum())
        assert e["agree_steps"] == int(((tr.actions == tr.expert_actions) & tr.expert_reachable).sum())


def _oscillating_policy() -> TensorDictModule:
    """One step toward the goal, one back, forever: never a success, never a wall."""

    def act(position, goal, step_count):
        toward = toward_goal_action(position, goal)
        odd = (step_count.reshape(-1) % 2) == 1
        return torch.where(odd, (toward + 2) % 4, toward)

    return TensorDictModule(act, in_keys=["position", "goal", "step_count"], out_keys=["action"])


def test_a_limit_above_the_envs_default_is_the_one_applied():
    """max_steps reaches the env: 250 steps (the env's own default is 200) of a policy
    that neither reaches the goal nor hits a wall end truncated at 250."""
    result = evaluate(_oscillating_policy(), HAND_MAPS[:1], 250)
    e = result.episodes[0]
    assert (e["steps"], e["truncated"], e["success"], e["collision"]) == (250, True, False, False)


def test_the_evaluation_is_greedy_whatever_the_callers_exploration_type():
    from memnav_rl.modules import make_policy

    torch.manual_seed(0)
    policy = make_policy("lstm", hidden=16)
    greedy = evaluate(policy, HAND_MAPS, 30)
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(1)
        inside = evaluate(policy, HAND_MAPS, 30)
    assert inside.episodes == greedy.episodes


def test_the_progress_bar_counts_steps_under_the_label(capsys):
    """``progress=True`` draws one bar over chunks x max_steps steps, named by the label
    (``"evaluate"`` without one); without it nothing is written."""
    evaluate(toward_goal_policy(), HAND_MAPS, 10, batch_size=2, progress=True, label="toward")
    err = capsys.readouterr().err
    assert "toward" in err and "20/20" in err and "step/s" in err
    evaluate(toward_goal_policy(), HAND_MAPS[:1], 10, progress=True)
    err = capsys.readouterr().err
    assert "evaluate" in err and "10/10" in err
    evaluate(toward_goal_policy(), HAND_MAPS, 10)
    assert capsys.readouterr().err == ""
