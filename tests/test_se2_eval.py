"""Tests for memnav_rl.evaluation.se2_eval: SE(2) success, collisions, path ratio, time."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv

from memnav_rl.envs import MapSpec, SE2NavEnv
from memnav_rl.evaluation import (
    SE2_MAX_STEPS,
    TWO_STEP_CYCLE_STEPS,
    SE2EvalResult,
    SE2Validation,
    ends_in_two_step_cycle,
    eval_set,
    evaluate,
    evaluate_se2,
    se2_eval_set,
)
from memnav_rl.experts import SE2Expert, SE2ExpertPolicy

MAPS = [MapSpec("cul_de_sac", 4, 0), MapSpec("parallel_walls", 4, 90), MapSpec("cul_de_sac", 6, 180)]
CULS = [MAPS[0], MAPS[2]]  # driving straight ahead ends in the U's closed end


def _constant(action):
    """A policy that always writes ``action`` (a primitive index or a (v, w) pair)."""
    value = torch.as_tensor(action)

    def act(obs):
        return value.expand(obs.shape[0], *value.shape).clone()

    return TensorDictModule(act, ["observation"], ["action"])


def _manual(maps, action, policy_fn, max_steps):
    """An independent loop: drive each map alone, summing chords and counting agreement."""
    out = []
    for spec in maps:
        env = TransformedEnv(SE2NavEnv([spec], batch_size=[1], max_steps=max_steps, seed=0,
                                       action=action), SE2Expert())
        td = env.reset()
        xy = td["pose"][0, :2].double()
        path, agree, steps, reward, abs_error = 0.0, 0, 0, 0.0, 0.0
        label_key = "expert_primitive" if action == "primitives" else "expert_action"
        while True:
            a = policy_fn(td)
            agree += int(bool(torch.equal(a, td[label_key])))
            if action == "continuous":  # |a - a_expert| averaged over (v, w)
                abs_error += float((a.double() - td[label_key].double()).abs().mean())
            td["action"] = a
            nxt = env.step(td)["next"]
            steps += 1
            path += float(torch.linalg.vector_norm(nxt["pose"][0, :2].double() - xy))
            xy = nxt["pose"][0, :2].double()
            if bool(nxt["done"].any()):
                reward = float(nxt["reward"])
                break
            td = nxt
        out.append({"path": path, "agree": agree, "steps": steps, "reward": reward,
                    "abs_error": abs_error})
    return out


def test_the_sets_are_the_grid_sets_maps_with_se2_step_limits():
    for name in ("interp", "extrap"):
        s = se2_eval_set(name)
        assert s.maps == eval_set(name).maps
        assert s.max_steps == SE2_MAX_STEPS[name]
    with pytest.raises(ValueError, match=r"se2 eval set name must be one of .* got 'train'"):
        se2_eval_set("train")


@pytest.mark.parametrize("action", ["primitives", "continuous"])
def test_the_expert_scores_full_success_ratio_one_and_its_own_path(action):
    result = evaluate_se2(SE2ExpertPolicy(action), MAPS, 300, action=action, label="expert")
    hand = _manual(MAPS, action, lambda td: td["expert_primitive" if action == "primitives"
                                                 else "expert_action"].clone(), 300)
    for ep, ref in zip(result.episodes, hand):
        assert ep["success"] and not ep["collision"] and not ep["truncated"]
        assert ep["steps"] == ref["steps"] == ep["expert_steps"]
        assert ep["path_length"] == pytest.approx(ref["path"], rel=1e-9)
        assert ep["expert_path_length"] == pytest.approx(ref["path"], rel=1e-9)
        assert ep["path_ratio"] == 1.0 and ep["agreement"] == 1.0
        assert ep["time_to_goal"] == pytest.approx(0.5 * ref["steps"])
    assert result.summary()["success"] == 1.0
    assert result.label == "expert"


def test_a_straight_driver_collides_and_its_path_is_half_a_metre_per_moving_step():
    result = evaluate_se2(_constant(0), CULS, 300, action="primitives")
    hand = _manual(CULS, "primitives", lambda td: torch.tensor([0]), 300)
    for ep, ref in zip(result.episodes, hand):
        assert ref["reward"] == -1.0
        assert ep["collision"] and not ep["success"] and ep["steps"] == ref["steps"]
        # straight at 1 m/s for 0.5 s; the colliding step leaves the robot where it was
        assert ep["path_length"] == pytest.approx(0.5 * (ep["steps"] - 1))
        assert math.isnan(ep["path_ratio"]) and math.isnan(ep["time_to_goal"])
        assert ep["agreement"] == pytest.approx(ref["agree"] / ref["steps"])
    assert result.summary()["collision"] == 1.0


def test_turning_in_place_times_out_without_moving():
    result = evaluate_se2(_constant([0.0, 1.0]), MAPS[:1], 40, action="continuous")
    ep = result.episodes[0]
    assert ep["truncated"] and ep["steps"] == 40 and ep["path_length"] == pytest.approx(0, abs=1e-9)
    hand = _manual(MAPS[:1], "continuous", lambda td: torch.tensor([[0.0, 1.0]]), 40)[0]
    assert ep["agreement"] == pytest.approx(hand["agree"] / 40)
    # |a - a_expert| averaged over steps and both components, from the manual loop's labels
    assert ep["action_error"] == pytest.approx(hand["abs_error"] / 40, rel=1e-6)
    assert ep["action_error"] > 0.1  # the expert drives forward: v differs on every step
    # the table's time-out column: the one episode timed out, none collided
    head, _, row, *_ = result.to_markdown().splitlines()
    cells = dict(zip(head.split(" | "), row.split(" | ")))
    assert cells["Collision %"] == "0.0" and cells["Time-out %"] == "100.0"


def _detour(label, count):
    """The expert's primitive, except the first three steps take the gentle left arc (1)."""
    return torch.where((count < 3).reshape(label.shape), torch.ones_like(label), label)


def test_a_detour_s_path_ratio_is_its_path_over_the_expert_s():
    # the expert recovers from three arcs to the left and reaches the goal by a longer path
    policy = TensorDictModule(_detour, ["expert_primitive", "step_count"], ["action"])
    result = evaluate_se2(policy, MAPS, 300)
    hand = _manual(MAPS, "primitives", lambda td: _detour(td["expert_primitive"], td["step_count"]), 300)
    expert = _manual(MAPS, "primitives", lambda td: td["expert_primitive"].clone(), 300)
    ratios = []
    for ep, ref, best in zip(result.episodes, hand, expert):
        assert ep["success"] and ref["reward"] == 1.0
        assert ep["path_length"] == pytest.approx(ref["path"], rel=1e-9)
        assert ep["expert_path_length"] == pytest.approx(best["path"], rel=1e-9)
        assert ep["path_ratio"] == pytest.approx(ref["path"] / best["path"], rel=1e-9)
        assert ep["path_ratio"] > 1.01
        assert ep["agreement"] == pytest.approx(ref["agree"] / ref["steps"])
        ratios.append(ref["path"] / best["path"])
    assert result.summary()["path_ratio"] == pytest.approx(sum(ratios) / len(ratios))


def test_aggregates_per_kind_and_length_match_a_hand_count():
    episodes = [
        {"kind": "cul_de_sac", "length": 3, "success": True, "collision": False, "truncated": False,
         "path_ratio": 1.2, "time_to_goal": 10.0, "agreement": 0.5, "action_error": math.nan},
        {"kind": "cul_de_sac", "length": 3, "success": False, "collision": True, "truncated": False,
         "path_ratio": math.nan, "time_to_goal": math.nan, "agreement": 0.25, "action_error": math.nan},
        {"kind": "parallel_walls", "length": 5, "success": True, "collision": False,
         "truncated": False, "path_ratio": 1.0, "time_to_goal": 4.0, "agreement": 1.0,
         "action_error": math.nan},
    ]
    result = SE2EvalResult(episodes, max_steps=400, action="primitives")
    rows = {r["kind"]: r for r in result.table()}
    assert rows["cul_de_sac"]["success"] == 0.5 and rows["cul_de_sac"]["collision"] == 0.5
    assert rows["cul_de_sac"]["path_ratio"] == 1.2 and rows["cul_de_sac"]["agreement"] == 0.375
    assert rows["all"]["success"] == pytest.approx(2 / 3)
    assert rows["all"]["time_to_goal"] == 7.0
    lengths = result.by_length()
    assert [r["length"] for r in lengths] == [3, 5] and lengths[1]["success"] == 1.0
    md = result.to_markdown()
    assert "| Cul-de-sac | 2 | 50.0 [" in md and "| All | 3 |" in md


def test_the_markdown_table_is_the_hand_count_of_every_column():
    # four episodes, one per outcome; every cell below is counted by hand
    nan = math.nan
    episodes = [
        {"kind": "cul_de_sac", "length": 3, "success": True, "collision": False, "truncated": False,
         "path_ratio": 1.2, "time_to_goal": 10.0, "agreement": 0.5, "action_error": nan},
        {"kind": "cul_de_sac", "length": 3, "success": False, "collision": True, "truncated": False,
         "path_ratio": nan, "time_to_goal": nan, "agreement": 0.25, "action_error": nan},
        {"kind": "parallel_walls", "length": 5, "success": True, "collision": False, "truncated": False,
         "path_ratio": 1.0, "time_to_goal": 4.0, "agreement": 1.0, "action_error": nan},
        {"kind": "parallel_walls", "length": 7, "success": False, "collision": False, "truncated": True,
         "path_ratio": nan, "time_to_goal": nan, "agreement": 0.0, "action_error": nan},
    ]

    def wilson(k, n, z=1.959963984540054):  # the score interval, written out
        p = k / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        return f"[{100 * (centre - half):.0f}, {100 * (centre + half):.0f}]"

    want = [
        "| Map type | Episodes | Success % | Collision % | Time-out % | Path ratio | "
        "Time to goal (s) | Agreement, mean of episodes % |",
        "|---|---|---|---|---|---|---|---|",
        # path ratio and time to goal over the successful episodes only
        f"| Parallel Walls | 2 | 50.0 {wilson(1, 2)} | 0.0 | 50.0 | 1.000 | 4.0 | 50.0 |",
        f"| Cul-de-sac | 2 | 50.0 {wilson(1, 2)} | 50.0 | 0.0 | 1.200 | 10.0 | 37.5 |",
        f"| All | 4 | 50.0 {wilson(2, 4)} | 25.0 | 25.0 | 1.100 | 7.0 | 43.8 |",
    ]
    assert wilson(1, 2) == "[9, 91]" and wilson(2, 4) == "[15, 85]"
    result = SE2EvalResult(episodes, max_steps=400, action="primitives")
    assert result.to_markdown().splitlines() == want
    # per length within one kind: the parallel walls' 5 succeeded, its 7 timed out
    walls = result.by_length("parallel_walls")
    assert [(r["length"], r["success"], r["truncated"]) for r in walls] == [(5, 1.0, 0.0), (7, 0.0, 1.0)]
    assert [(r["length"], r["episodes"]) for r in result.by_length("cul_de_sac")] == [(3, 2)]
    # a kind with no episode: every rate undefined, not a division by zero
    empty = result.summary("no_such_kind")
    assert empty["episodes"] == 0 and all(math.isnan(empty[k]) for k in ("success", "collision", "truncated"))
    assert all(math.isnan(b) for b in empty["success_ci"])
    # continuous actions: the mean |a - a_expert| over the episodes that have one
    errors = [0.2, 0.4, nan, 0.9]
    cont = SE2EvalResult([{**e, "action_error": a} for e, a in zip(episodes, errors)], 400, "continuous")
    assert cont.summary()["action_error"] == pytest.approx(0.5)
    assert cont.summary("cul_de_sac")["action_error"] == pytest.approx(0.3)


def test_json_round_trip_keeps_nan(tmp_path):
    result = evaluate_se2(_constant(0), MAPS[:1], 50, action="primitives", label="straight")
    back = SE2EvalResult.from_json(result.to_json(tmp_path / "r.json"))
    assert back.label == "straight" and back.max_steps == 50
    assert math.isnan(back.episodes[0]["path_ratio"])
    assert back.episodes[0]["steps"] == result.episodes[0]["steps"]


def test_validation_scores_expert_and_straight_driver():
    val = SE2Validation(MAPS, action="primitives", max_steps=300)
    assert val(SE2ExpertPolicy("primitives")) == {
        "success": 1.0, "accuracy": 1.0, "accuracy_steps": 1.0, "accuracy_episodes": 1.0,
        "collision": 0.0, "episodes": 3.0,
    }
    # straight ahead: into the closed end of both U's, through the parallel walls' gap
    straight = val(_constant(0))
    assert straight["success"] == pytest.approx(1 / 3) and straight["collision"] == pytest.approx(2 / 3)
    # accuracy pools the steps of all maps: agreeing steps / steps, from the manual loop
    hand = _manual(MAPS, "primitives", lambda td: torch.tensor([0]), 300)
    pooled = sum(h["agree"] for h in hand) / sum(h["steps"] for h in hand)
    assert 0 < pooled < 1
    assert straight["accuracy"] == pytest.approx(pooled)


def test_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match=r"action must be one of \('primitives', 'continuous'\), got 'grid'"):
        evaluate_se2(_constant(0), MAPS, 10, action="grid")
    with pytest.raises(TypeError, match="maps must be a non-empty sequence"):
        evaluate_se2(_constant(0), "interp", 10)
    with pytest.raises(ValueError, match="max_steps must be an int >= 1, got 0"):
        evaluate_se2(_constant(0), MAPS, 0)
    with pytest.raises(ValueError, match=r"'action' must be \[1, 2\] float"):
        evaluate_se2(_constant(0), MAPS[:1], 10, action="continuous")


@pytest.mark.parametrize(
    "maps, error, match",
    [("interp", TypeError, "maps must be a non-empty sequence of MapSpec"),
     ([1, 2], TypeError, "maps must hold MapSpec instances only; item 0 is int"),
     ([], ValueError, "maps must hold at least one MapSpec")],
)
def test_a_bad_maps_argument_raises_what_evaluate_raises(maps, error, match):
    """The grid's evaluate and the SE(2) evaluation (and its validator) refuse the same
    bad ``maps`` with the same error type and a message naming the argument."""
    for call in (lambda: evaluate_se2(_constant(0), maps, 10),
                 lambda: SE2Validation(maps),
                 lambda: evaluate(_constant(0), maps, 10)):
        with pytest.raises(error, match=match):
            call()


def _biased(p_straight: float):
    """A stochastic primitive policy: straight (0) with ``p_straight``, else turn left in
    place (5); its mode is straight for ``p_straight > 0.5``."""
    from tensordict.nn import InteractionType
    from torchrl.modules import ProbabilisticActor

    probs = torch.zeros(7)
    probs[0], probs[5] = p_straight, 1 - p_straight
    logits = torch.log(probs.clamp_min(1e-30))

    def head(obs):
        return logits.expand(obs.shape[0], 7).clone()

    return ProbabilisticActor(TensorDictModule(head, ["observation"], ["logits"]), in_keys=["logits"],
                              distribution_class=torch.distributions.Categorical,
                              default_interaction_type=InteractionType.DETERMINISTIC)


def _steps_paths(result):
    return [(e["steps"], round(e["path_length"], 9), e["success"], e["collision"]) for e in result.episodes]


def test_greedy_evaluation_acts_with_the_mode_and_a_point_mass_samples_the_same():
    greedy = evaluate_se2(_biased(0.6), CULS, 300)
    assert _steps_paths(greedy) == _steps_paths(evaluate_se2(_constant(0), CULS, 300))
    assert greedy.extra == {"exploration": "greedy"}
    point = evaluate_se2(_biased(1.0), CULS, 300, exploration="sampled", sample_seed=3)
    assert _steps_paths(point) == _steps_paths(greedy)


def test_sampled_evaluation_is_seeded_leaves_the_callers_stream_and_follows_the_draws(tmp_path):
    torch.manual_seed(123)
    before = torch.get_rng_state()
    one = evaluate_se2(_biased(0.6), CULS, 300, exploration="sampled", sample_seed=0)
    assert torch.equal(torch.get_rng_state(), before)  # forked, not consumed
    again = evaluate_se2(_biased(0.6), CULS, 300, exploration="sampled", sample_seed=0)
    other = evaluate_se2(_biased(0.6), CULS, 300, exploration="sampled", sample_seed=1)
    assert _steps_paths(one) == _steps_paths(again)
    assert _steps_paths(one) != _steps_paths(other)
    # every step either drives 0.5 m straight or turns in place: the moving steps are the
    # straight draws (the colliding step leaves the robot in place), so some draws turned
    for ep in one.episodes:
        moving = ep["path_length"] / 0.5
        assert moving == pytest.approx(round(moving), abs=1e-4)  # float32 poses
        assert round(moving) < ep["steps"] - int(ep["collision"])
    assert one.extra == {"exploration": "sampled", "sample_seed": 0}
    assert SE2EvalResult.from_json(one.to_json(tmp_path / "s.json")).extra == one.extra
    with pytest.raises(ValueError, match=r"exploration must be one of \('greedy', 'sampled'\), got 'mean'"):
        evaluate_se2(_biased(0.6), CULS, 10, exploration="mean")


def test_agreement_is_reported_under_both_weightings():
    """``agreement`` (mean of episodes) and ``agreement_steps`` (counted steps pooled),
    hand-counted; rows without the counts (older JSON) are rebuilt from agreement·steps."""
    rows = [
        {"kind": "cul_de_sac", "length": 3, "success": False, "collision": True, "truncated": False,
         "path_ratio": math.nan, "time_to_goal": math.nan, "steps": 10, "scored_steps": 8,
         "agree_steps": 2, "agreement": 0.25, "action_error": math.nan},
        {"kind": "cul_de_sac", "length": 3, "success": True, "collision": False, "truncated": False,
         "path_ratio": 1.0, "time_to_goal": 2.0, "steps": 2, "scored_steps": 2,
         "agree_steps": 2, "agreement": 1.0, "action_error": math.nan},
    ]
    row = SE2EvalResult(rows, max_steps=400, action="primitives").summary()
    assert row["agreement"] == pytest.approx((0.25 + 1.0) / 2)
    assert row["agreement_steps"] == pytest.approx(4 / 10)
    old = [{k: v for k, v in r.items() if k not in ("scored_steps", "agree_steps")} for r in rows]
    # without the counts every step weighs: (0.25 * 10 + 1.0 * 2) / 12
    assert SE2EvalResult(old, 400, "primitives").summary()["agreement_steps"] == pytest.approx(4.5 / 12)


def _alternating(first=5, second=6):
    """A policy that turns in place one way, then the other: ``first`` on even steps."""

    def act(count):
        return torch.where(count.reshape(-1) % 2 == 0, first, second).long()

    return TensorDictModule(act, ["step_count"], ["action"])


def _alternates_brute_force(actions, truncated, steps):
    """The definition written out: timed out, and in the last ``steps`` actions the even
    places hold one primitive, the odd places another."""
    tail = list(actions)[-steps:]
    return (truncated and len(actions) >= steps and len(set(tail[0::2])) == 1
            and len(set(tail[1::2])) == 1 and tail[0] != tail[1])


def test_a_two_step_cycle_is_an_alternation_of_two_primitives_up_to_the_time_out():
    k = TWO_STEP_CYCLE_STEPS
    cycle = [0] * 7 + [5, 6] * (k // 2)
    assert ends_in_two_step_cycle(cycle, truncated=True)
    assert ends_in_two_step_cycle(np.asarray(cycle), truncated=True)  # an array works too
    assert not ends_in_two_step_cycle([5, 6, 0] * k, truncated=True)  # period 3
    assert not ends_in_two_step_cycle([5] * 2 * k, truncated=True)  # one primitive, period 1
    assert not ends_in_two_step_cycle([*cycle, 0], truncated=True)  # stops before the end
    assert not ends_in_two_step_cycle(cycle, truncated=False)  # a collision (or the goal)
    assert not ends_in_two_step_cycle([5, 6] * (k // 2 - 1), truncated=True)  # too short
    # the window is exactly k: k - 1 alternating steps after a repeat are not enough
    almost = [0, 5] + [5, 6] * ((k - 2) // 2) + [5]
    assert len(almost) == k + 1 and not ends_in_two_step_cycle(almost, truncated=True)
    assert ends_in_two_step_cycle(almost, truncated=True, steps=k - 1)
    with pytest.raises(ValueError, match="steps must be an int >= 2, got 1"):
        ends_in_two_step_cycle(cycle, truncated=True, steps=1)
    with pytest.raises(ValueError, match="actions must be a 1-d sequence of primitive"):
        ends_in_two_step_cycle([[5, 6]] * k, truncated=True)
    with pytest.raises(ValueError, match="actions must be a 1-d sequence of primitive"):
        ends_in_two_step_cycle([0.0, 1.0] * k, truncated=True)


@given(st.lists(st.integers(0, 2), max_size=14), st.booleans(), st.integers(2, 8))
def test_two_step_cycles_match_the_definition_written_out(actions, truncated, steps):
    assert ends_in_two_step_cycle(actions, truncated, steps) == _alternates_brute_force(
        actions, truncated, steps)


def test_evaluation_counts_a_turn_left_turn_right_policy_as_a_cycle_and_the_expert_not(tmp_path):
    alternating = evaluate_se2(_alternating(), MAPS, 40, label="alternating")
    for ep, traj in zip(alternating.episodes, alternating.trajectories):
        assert ep["truncated"] and not ep["collision"] and ep["cycle"] is True
        assert traj.actions.tolist() == [5, 6] * 20
        # turning in place: the robot stays where it started, its heading back every 2 steps
        np.testing.assert_allclose(traj.poses[:, :2], traj.poses[:1, :2].repeat(41, 0), atol=1e-6)
        back = np.angle(np.exp(1j * (traj.poses[::2, 2] - traj.poses[0, 2])))  # wrapped
        np.testing.assert_allclose(back, 0.0, atol=1e-5)
    assert alternating.summary()["cycle"] == 1.0
    # the same policy shifted by one step alternates too; one that only turns one way does not
    assert all(e["cycle"] for e in evaluate_se2(_alternating(6, 5), MAPS[:1], 40).episodes)
    assert not any(e["cycle"] for e in evaluate_se2(_constant(5), MAPS[:1], 40).episodes)
    expert = evaluate_se2(SE2ExpertPolicy("primitives"), MAPS, 300)
    assert [e["cycle"] for e in expert.episodes] == [False] * len(MAPS)
    assert expert.summary()["cycle"] == 0.0
    # the flag survives JSON; continuous actions and older JSON have none (NaN share)
    back = SE2EvalResult.from_json(alternating.to_json(tmp_path / "a.json"))
    assert [e["cycle"] for e in back.episodes] == [True] * len(MAPS) and back.trajectories == []
    continuous = evaluate_se2(SE2ExpertPolicy("continuous"), MAPS[:1], 300, action="continuous")
    assert "cycle" not in continuous.episodes[0] and math.isnan(continuous.summary()["cycle"])
    old = [{k: v for k, v in e.items() if k != "cycle"} for e in alternating.episodes]
    assert math.isnan(SE2EvalResult(old, 40, "primitives").summary()["cycle"])


def test_the_trajectory_is_the_episode_s_poses_actions_and_the_expert_s_final_map():
    """Against an independent loop: one env per map, driven step by step."""
    result = evaluate_se2(SE2ExpertPolicy("primitives"), MAPS, 300)
    for spec, traj, ep in zip(MAPS, result.trajectories, result.episodes):
        expert = SE2Expert()
        env = TransformedEnv(SE2NavEnv([spec], batch_size=[1], max_steps=300, seed=0,
                                       action="primitives"), expert)
        td = env.reset()
        poses, actions = [td["pose"][0].double().numpy()], []
        while True:
            td["action"] = td["expert_primitive"].clone()
            actions.append(int(td["action"]))
            nxt = env.step(td)["next"]
            poses.append(nxt["pose"][0].double().numpy())
            if bool(nxt["done"].any()):
                break
            td = nxt
        assert len(traj.poses) == ep["steps"] + 1 == len(poses)
        np.testing.assert_allclose(traj.poses, np.stack(poses), atol=1e-9)
        assert traj.actions.tolist() == actions == traj.expert_actions.tolist()
        h, w = spec.shape
        assert traj.known.shape == (h, w)
        np.testing.assert_array_equal(traj.known, expert.occupancy[0, :h, :w].numpy())
        # it saw some walls and no cell it marked occupied is free on the true map
        grid, _, _ = spec.build()
        assert (traj.known == 2).any() and grid[traj.known == 2].all()


def test_every_row_names_its_map_and_the_expert_run_it_is_scored_against():
    """Each row's map fields are its MapSpec's; the expert's own run scores every step."""
    result = evaluate_se2(SE2ExpertPolicy("primitives"), MAPS, 300)
    hand = _manual(MAPS, "primitives", lambda td: td["expert_primitive"].clone(), 300)
    for i, (spec, ep, ref) in enumerate(zip(MAPS, result.episodes, hand)):
        assert (ep["index"], ep["kind"], ep["length"], ep["orientation"]) == (
            i, spec.kind, spec.length, spec.orientation)
        assert ep["expert_success"] is True and ep["expert_steps"] == ref["steps"]
        # the expert had a path on every step, and agreed with itself on each
        assert ep["scored_steps"] == ep["agree_steps"] == ref["steps"]
        assert math.isnan(ep["action_error"])  # primitives have no (v, w) error


def test_env_arguments_reach_both_runs_and_the_json_keeps_every_field(tmp_path):
    """``env_kwargs`` drive the expert's reference run and the policy's, and a reference
    run at one ``dt`` is never reused at another; the JSON round trip keeps the settings."""
    # dt named at its default value: the same argument names, another value below
    default = evaluate_se2(SE2ExpertPolicy("continuous"), MAPS, 600, action="continuous",
                           env_kwargs={"dt": 0.5})
    fine = evaluate_se2(SE2ExpertPolicy("continuous"), MAPS, 600, action="continuous",
                        env_kwargs={"dt": 0.25})
    hand = _manual(MAPS, "continuous", lambda td: td["expert_action"].clone(), 600)
    for ep, slow, ref in zip(fine.episodes, default.episodes, hand):
        assert slow["steps"] == slow["expert_steps"] == ref["steps"]
        # half the step, about twice the steps: the expert's run at dt = 0.25 is its own
        assert ep["success"] and ep["steps"] == ep["expert_steps"] > 1.5 * ref["steps"]
        assert ep["time_to_goal"] == pytest.approx(0.25 * ep["steps"])
        assert ep["path_ratio"] == 1.0
    assert fine.dt == 0.25 and default.dt == 0.5
    assert len(fine.trajectories) == len(MAPS)
    assert [len(t.actions) for t in fine.trajectories] == [e["steps"] for e in fine.episodes]
    back = SE2EvalResult.from_json(fine.to_json(tmp_path / "a" / "b" / "fine.json"))
    assert (back.action, back.dt, back.max_steps) == ("continuous", 0.25, 600)
    assert back.episodes == fine.episodes  # the expert's continuous rows hold no NaN


def test_batches_of_maps_run_apart_each_with_its_own_seeded_draws():
    """``batch_size`` splits the maps; chunk ``k`` starting at map ``s`` draws from
    ``sample_seed + s``, so it equals that chunk evaluated alone with that seed."""
    maps = [*CULS, MAPS[1]]
    chunked = evaluate_se2(_biased(0.6), maps, 300, exploration="sampled", sample_seed=5,
                           batch_size=2)
    first = evaluate_se2(_biased(0.6), maps[:2], 300, exploration="sampled", sample_seed=5)
    last = evaluate_se2(_biased(0.6), maps[2:], 300, exploration="sampled", sample_seed=7)
    assert _steps_paths(chunked) == _steps_paths(first) + _steps_paths(last)
    assert [e["index"] for e in chunked.episodes] == [0, 1, 2]
    # all at once, the third map draws from a different stream
    together = evaluate_se2(_biased(0.6), maps, 300, exploration="sampled", sample_seed=5)
    assert _steps_paths(together)[2] != _steps_paths(last)[0]
    # the default sample_seed is 0
    default = evaluate_se2(_biased(0.6), maps, 300, exploration="sampled")
    assert _steps_paths(default) == _steps_paths(
        evaluate_se2(_biased(0.6), maps, 300, exploration="sampled", sample_seed=0))
    assert _steps_paths(default) != _steps_paths(
        evaluate_se2(_biased(0.6), maps, 300, exploration="sampled", sample_seed=1))
    with pytest.raises(ValueError, match="batch_size must be an int >= 1, got 0"):
        evaluate_se2(_constant(0), maps, 10, batch_size=0)


def test_the_env_seed_sets_random_start_headings_for_the_expert_and_the_policy():
    """With ``start_heading="random"`` the seed picks each start: the policy's run and the
    expert's reference run start alike (the expert driving matches its own reference)."""
    kwargs = {"start_heading": "random"}
    for seed in (0, 3):
        result = (evaluate_se2(SE2ExpertPolicy("primitives"), MAPS, 400, env_kwargs=kwargs)
                  if seed == 0 else
                  evaluate_se2(SE2ExpertPolicy("primitives"), MAPS, 400, env_kwargs=kwargs,
                               seed=seed))
        env = SE2NavEnv(MAPS, batch_size=[len(MAPS)], seed=seed, sampling="cycle", **kwargs)
        starts = env.reset()["pose"].double().numpy()
        for ep, traj, start in zip(result.episodes, result.trajectories, starts):
            np.testing.assert_allclose(traj.poses[0], start, atol=1e-9)
            assert ep["steps"] == ep["expert_steps"] and ep["path_ratio"] == 1.0
    # the two seeds start differently (else the test above could not tell them apart)
    other = SE2NavEnv(MAPS, batch_size=[len(MAPS)], seed=1, sampling="cycle", **kwargs)
    assert not torch.equal(other.reset()["pose"], env.reset()["pose"])


def _recording(inner, seen):
    """``inner``, recording its train flag and the exploration type at every call."""
    from torchrl.envs.utils import exploration_type

    class Recording(torch.nn.Module):
        def forward(self, td):
            seen.append((self.training, exploration_type()))
            return inner(td)

    return Recording()


def test_evaluation_runs_the_policy_in_eval_mode_and_gives_its_mode_back():
    from torchrl.envs.utils import ExplorationType

    for evaluate_with in (lambda p: evaluate_se2(p, MAPS[:1], 10),
                          lambda p: SE2Validation(MAPS[:1], max_steps=10)(p)):
        for mode in (True, False):
            seen = []
            policy = _recording(_constant(0), seen).train(mode)
            evaluate_with(policy)
            assert seen and all(s == (False, ExplorationType.DETERMINISTIC) for s in seen)
            assert policy.training is mode
    # a plain callable (no train flag) is evaluated as it is
    calls = []

    def plain(td):
        calls.append(1)
        return _constant(0)(td)

    assert evaluate_se2(plain, MAPS[:1], 10).episodes[0]["steps"] == len(calls) > 0
    calls.clear()
    assert SE2Validation(MAPS[:1], max_steps=10)(plain)["episodes"] == 1.0 and calls

    class Flagged:  # a callable with a training flag that is not a torch module
        training = True

        def __call__(self, td):
            return _constant(0)(td)

    assert SE2Validation(MAPS[:1], max_steps=10)(Flagged())["episodes"] == 1.0


def test_validation_scores_what_evaluate_se2_scores_with_the_same_settings():
    """Every setting of the validator reaches its run: action, step limit, env arguments,
    tolerance, seed and the policy's primer (an LSTM reads its recurrent state)."""
    from memnav_rl.modules import make_policy

    val = SE2Validation(MAPS)
    assert (val.action, val.max_steps, val.seed, val.env_kwargs) == ("primitives", 400, 0, {})
    with pytest.raises(ValueError, match="max_steps must be an int >= 1, got 0"):
        SE2Validation(MAPS, max_steps=0)
    kwargs = {"dt": 0.25, "start_heading": "random"}
    wobbly = _constant([0.1, 1.3])  # turns nearly in place: agrees while the expert turns left
    for seed in (0, 4):
        got = SE2Validation(MAPS, "continuous", 80, kwargs, tolerance=0.45, seed=seed)(wobbly)
        ref = evaluate_se2(wobbly, MAPS, 80, action="continuous", env_kwargs=kwargs,
                           tolerance=0.45, seed=seed).summary()
        assert got["success"] == ref["success"] and got["collision"] == ref["collision"]
        assert got["accuracy"] == pytest.approx(ref["agreement_steps"])
        assert 0 < got["accuracy"] < 1
    # each of those settings changes the score, so the equality above is not vacuous
    base = SE2Validation(MAPS, "continuous", 80, kwargs, tolerance=0.45, seed=0)(wobbly)
    for changed in (SE2Validation(MAPS, "continuous", 80, kwargs, tolerance=0.45, seed=4),
                    SE2Validation(MAPS, "continuous", 80, kwargs, tolerance=0.2, seed=0),
                    SE2Validation(MAPS, "continuous", 80, {"start_heading": "random"},
                                  tolerance=0.45, seed=0)):
        assert changed(wobbly)["accuracy"] != base["accuracy"]
    # the defaults are seed 0 and 400 steps
    assert SE2Validation(MAPS, env_kwargs=kwargs)(_constant(0)) == SE2Validation(
        MAPS, "primitives", 400, kwargs, seed=0)(_constant(0))
    lstm = make_policy("lstm", obs_dim=146, num_actions=7, hidden=16)
    torch.manual_seed(0)
    got = SE2Validation(CULS, max_steps=30)(lstm)
    ref = evaluate_se2(lstm, CULS, 30).summary()
    assert got["success"] == ref["success"] and got["accuracy"] == pytest.approx(ref["agreement_steps"])


def test_continuous_agreement_is_within_the_tolerance_inclusive():
    """The expert's own action agrees at tolerance 0 (``|a - a_expert| <= 0``); a (v, w)
    off by exactly 0.25 in v agrees at 0.25, not below."""
    exact = evaluate_se2(SE2ExpertPolicy("continuous"), MAPS[:1], 300, action="continuous",
                         tolerance=0.0)
    assert exact.episodes[0]["agreement"] == 1.0

    def off(label):  # v moved by 0.25 = 2**-2 inside [0, v_max]: exact in float32
        v = label[:, :1]
        return torch.cat([torch.where(v >= 0.25, v - 0.25, v + 0.25), label[:, 1:]], -1)

    policy = TensorDictModule(off, ["expert_action"], ["action"])
    at = evaluate_se2(policy, MAPS[:1], 20, action="continuous", tolerance=0.25)
    below = evaluate_se2(policy, MAPS[:1], 20, action="continuous", tolerance=0.2499)
    assert at.episodes[0]["agreement"] == 1.0 and below.episodes[0]["agreement"] == 0.0


def test_an_action_of_the_wrong_shape_or_type_is_refused_by_name():
    def ints(shape):
        return TensorDictModule(lambda obs: torch.zeros(shape, dtype=torch.int64),
                                ["observation"], ["action"])

    with pytest.raises(ValueError, match=r"action='primitives' the policy's 'action' must be \[1\] int64"):
        evaluate_se2(ints((1, 1)), MAPS[:1], 10)
    with pytest.raises(ValueError, match=r"action='continuous' the policy's 'action' must be \[1, 2\] float"):
        evaluate_se2(ints((1, 2)), MAPS[:1], 10, action="continuous")
    with pytest.raises(ValueError, match="policy did not write 'action'"):
        evaluate_se2(TensorDictModule(lambda obs: obs, ["observation"], ["other"]), MAPS[:1], 10)
    # an int32 primitive is accepted, and the trajectory stores it as int64
    result = evaluate_se2(_constant(torch.tensor(0, dtype=torch.int32)), CULS, 50)
    assert all(t.actions.dtype == np.int64 for t in result.trajectories)
    assert _steps_paths(result) == _steps_paths(evaluate_se2(_constant(0), CULS, 50))


def _turn(length):
    """A (v, w) that turns nearly in place, faster on longer obstacles: ``[B, 2]``."""
    w = 0.25 * length.reshape(-1, 1).double()
    return torch.cat([torch.full_like(w, 0.1), w], -1).float()


def _sometimes_unreachable(count, length):
    """:func:`_turn` and, posing as the expert, no path on every third step."""
    return _turn(length), (count.reshape(-1, 1) % 3 != 0)


def test_steps_without_an_expert_path_count_toward_neither_agreement_nor_action_error():
    """Per map, against a loop driving it alone: the mean |a - a_expert| and the agreement
    over the steps where the expert had a path only."""
    policy = TensorDictModule(_sometimes_unreachable, ["step_count", "obstacle_length"],
                              ["action", "expert_reachable"])
    maps = CULS  # obstacle lengths 4 and 6: two different turn rates
    result = evaluate_se2(policy, maps, 30, action="continuous", tolerance=0.45)
    for spec, ep in zip(maps, result.episodes):
        env = TransformedEnv(SE2NavEnv([spec], batch_size=[1], max_steps=30, seed=0,
                                       action="continuous"), SE2Expert())
        td = env.reset()
        errors, agree = [], 0
        for t in range(30):
            act, label = _turn(td["obstacle_length"]), td["expert_action"]
            if t % 3 != 0:
                errors.append(float((act.double() - label.double()).abs().mean()))
                agree += int(bool(((act - label).abs() <= 0.45).all()))
            td["action"] = act
            td = env.step(td)["next"]
        assert ep["steps"] == 30 and ep["scored_steps"] == len(errors) == 20
        assert ep["agree_steps"] == agree
        assert ep["action_error"] == pytest.approx(sum(errors) / len(errors), rel=1e-6)
    # the two maps' errors differ: each is its own map's, not the batch's mean
    assert abs(result.episodes[0]["action_error"] - result.episodes[1]["action_error"]) > 0.01


def test_a_zigzag_that_reaches_the_goal_is_no_cycle_though_it_alternates_to_the_end():
    """Only a time-out can end in a cycle: arcs left and right in turn (gentle, at a low
    w_max) reach the goal through 8 m parallel walls after 26 alternating steps."""
    maps = [MapSpec("parallel_walls", 8, 0)]
    result = evaluate_se2(_alternating(1, 2), maps, 300, env_kwargs={"w_max": 0.1})
    ep, traj = result.episodes[0], result.trajectories[0]
    assert ep["success"] and ep["steps"] >= TWO_STEP_CYCLE_STEPS
    assert traj.actions.tolist() == [1, 2] * (ep["steps"] // 2) + [1] * (ep["steps"] % 2)
    assert ends_in_two_step_cycle(traj.actions, truncated=True)  # had it timed out
    assert ep["cycle"] is False


def test_a_named_set_is_that_set_s_maps_for_the_seed_and_keeps_both():
    for name in ("interp", "extrap"):
        s = se2_eval_set(name, seed=2)
        assert (s.name, s.seed) == (name, 2)
        assert s.maps == eval_set(name, 2).maps
    assert se2_eval_set("extrap", seed=2).maps != se2_eval_set("extrap").maps


def test_the_labelled_env_runs_the_given_maps_steps_and_arguments():
    from memnav_rl.evaluation import se2_labelled_env

    env = se2_labelled_env(MAPS)
    base = env.base_env
    assert base.batch_size == torch.Size([3]) and base.action_mode == "primitives"
    td = env.reset()
    for t in range(1, 401):  # turning in place until the default limit, 400 steps
        td["action"] = torch.full((3,), 5)
        td = env.step(td)["next"]
        assert bool(td["truncated"].all()) is (t == 400)
    turning = se2_labelled_env(MAPS[:1], "continuous", 7, env_kwargs={"w_max": 0.5})
    assert turning.base_env.action_mode == "continuous" and turning.base_env.w_max == 0.5
    td = turning.reset()
    for _ in range(7):
        td["action"] = torch.tensor([[0.0, 0.5]])
        td = turning.step(td)["next"]
    assert bool(td["truncated"].all())  # the 7-step limit
    # seed 0 is the default: the random start headings of seed 0, not of seed 1
    pose = {s: se2_labelled_env(MAPS, seed=s, env_kwargs={"start_heading": "random"}).reset()["pose"]
            for s in (0, 1)}
    default = se2_labelled_env(MAPS, env_kwargs={"start_heading": "random"}).reset()["pose"]
    assert torch.equal(default, pose[0]) and not torch.equal(default, pose[1])
