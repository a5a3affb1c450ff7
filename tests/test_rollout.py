"""Tests for memnav_rl._rollout (public as memnav_rl.evaluation.rollout): the one greedy
rollout loop under validation, ``evaluate`` and ``evaluate_se2``, and its accuracy rule."""

import ast
import functools
import math
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

import memnav_rl
from memnav_rl._rollout import _missing_in_keys
from memnav_rl.envs import GridNavEnv, MapSpec
from memnav_rl.evaluation import SE2Validation, eval_set, evaluate, evaluate_se2
from memnav_rl.evaluation.rollout import (
    Rollout,
    accuracy_episodes,
    accuracy_steps,
    episode_accuracy,
    rollout_episodes,
)
from memnav_rl.experts import AStarExpert, ExpertPolicy
from memnav_rl.modules import make_policy
from memnav_rl.trainers import GreedyValidation

MAX_STEPS = 60


class _WalledGoal(MapSpec):
    """A paper map with a wall across the whole map one cell before the goal.

    The goal cannot be reached. The expert counts unknown cells as free, so it has a path
    until its scans have shown it the whole wall; from then on ``"expert_reachable"`` is
    False and its label is the fixed one. The override is on ``build_canonical`` so that
    the env's lidar (traced on the canonical map, then turned) sees the wall too.
    """

    def build_canonical(self):
        grid, start, goal = super().build_canonical()
        grid[:, goal[1] - 1] = True
        return grid, start, goal


PAPER_MAPS = [
    MapSpec("parallel_walls", 3, 0),
    MapSpec("cul_de_sac", 5, 90),
    MapSpec("cul_de_sac", 3, 180),
    MapSpec("parallel_walls", 7, 270),
]
# the scripted walker below heads for the wall on the first two, the expert on all three
WALLED = [
    _WalledGoal("parallel_walls", 2, 0),
    _WalledGoal("parallel_walls", 4, 0),
    _WalledGoal("cul_de_sac", 3, 90),
]
MAPS = PAPER_MAPS + WALLED


class _Script(torch.nn.Module):
    """The action at step ``t`` is ``actions[min(t, len - 1)]`` (read from ``"step_count"``)."""

    def __init__(self, actions):
        super().__init__()
        self.register_buffer("actions", torch.tensor(actions, dtype=torch.int64))

    def forward(self, step_count):
        return self.actions[step_count.reshape(-1).clamp(max=len(self.actions) - 1)]


def _script():
    # a detour up and back, a step left, then straight on (the axis' direction on a turned
    # map differs, so each map sees a different mix of agreeing and disagreeing steps)
    return TensorDictModule(_Script([1, 1, 2, 0, 1, 3, 1]), ["step_count"], ["action"])


def _lstm():
    torch.manual_seed(0)
    return make_policy("lstm", hidden=16)


POLICIES = {"expert": ExpertPolicy, "script": _script, "lstm": _lstm}


def _env(maps, max_steps):
    return TransformedEnv(
        GridNavEnv(maps, batch_size=[len(maps)], max_steps=max_steps, seed=0, sampling="cycle"),
        AStarExpert(),
    )


def _alone(spec, policy, max_steps):
    """An independent run of one map: TorchRL's own ``env.rollout`` until the episode ends."""
    primer = getattr(policy, "make_tensordict_primer", lambda: None)()
    transforms = [AStarExpert()] + ([primer] if primer is not None else [])
    env = TransformedEnv(GridNavEnv([spec], batch_size=[1], max_steps=max_steps, seed=0),
                         Compose(*transforms))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(max_steps, policy)
    return (td["action"][0].numpy(), td["expert_action"][0].numpy(),
            td["expert_reachable"][0, :, 0].numpy(), float(td["next", "reward"][0, -1]))


@pytest.mark.parametrize("name", list(POLICIES))
def test_validation_and_evaluate_give_the_same_success_and_accuracy(name):
    """On paper maps and walled-goal maps (steps without an expert path), the trainer's
    validation and ``evaluate`` agree on success and on the accuracy under each
    weighting, and both equal a hand count from the episodes' recorded actions, labels
    and reachability, which an independent per-map ``env.rollout`` reproduces."""
    policy = POLICIES[name]()
    result = evaluate(policy, MAPS, MAX_STEPS)
    val = GreedyValidation(functools.partial(_env, MAPS, MAX_STEPS), MAX_STEPS)(policy)

    agree, scored, wins = [], [], []
    for spec, e, tr in zip(MAPS, result.episodes, result.trajectories):
        actions, labels, reachable, last_reward = _alone(spec, policy, MAX_STEPS)
        np.testing.assert_array_equal(tr.actions, actions)
        np.testing.assert_array_equal(tr.expert_actions, labels)
        np.testing.assert_array_equal(tr.expert_reachable, reachable)
        hits = int(((actions == labels) & reachable).sum())
        assert (e["steps"], e["scored_steps"], e["agree_steps"]) == (
            len(actions), int(reachable.sum()), hits)
        if reachable.any():
            assert e["class_accuracy"] == pytest.approx(hits / reachable.sum())
        else:
            assert math.isnan(e["class_accuracy"])
        assert e["success"] == (last_reward > 0)
        agree.append(hits)
        scored.append(int(reachable.sum()))
        wins.append(last_reward > 0)

    assert val["episodes"] == len(MAPS)
    assert val["success"] == pytest.approx(np.mean(wins))
    pooled = sum(agree) / sum(scored)
    per_episode = np.mean([a / s for a, s in zip(agree, scored) if s])
    assert val["accuracy_steps"] == pytest.approx(pooled) == val["accuracy"]
    assert val["accuracy_episodes"] == pytest.approx(per_episode)
    # the table's columns under both weightings, per kind, from the same hand count
    for row in result.table():
        idx = [i for i, m in enumerate(MAPS) if m.kind == row["kind"]]
        a, s = [agree[i] for i in idx], [scored[i] for i in idx]
        assert row["accuracy_steps_pct"] == pytest.approx(100 * sum(a) / sum(s))
        assert row["accuracy_episodes_pct"] == pytest.approx(
            100 * np.mean([x / y for x, y in zip(a, s) if y]))
        assert row["class_acc_pct"] == row["accuracy_episodes_pct"]
    assert result.table(accuracy="step")[0]["class_acc_pct"] == pytest.approx(
        result.table()[0]["accuracy_steps_pct"])


def test_the_walled_goal_maps_have_steps_without_an_expert_path_and_the_rule_matters():
    """The maps above do exercise the rule: on the walled-goal maps some steps do not
    count, and counting them would change the scripted walker's accuracy."""
    n = len(PAPER_MAPS)
    result = evaluate(_script(), MAPS, MAX_STEPS)
    walled = result.episodes[n : n + 2]
    assert all(0 < e["scored_steps"] < e["steps"] for e in walled)
    assert all(e["scored_steps"] == e["steps"] for e in result.episodes[:n])
    every_step = [float((tr.actions == tr.expert_actions).mean()) for tr in result.trajectories[n : n + 2]]
    assert every_step != pytest.approx([e["class_accuracy"] for e in walled])
    # the expert walks up to the wall on every walled map, and agrees with its own labels
    expert = evaluate(ExpertPolicy(), WALLED, MAX_STEPS)
    assert all(0 < e["scored_steps"] < e["steps"] for e in expert.episodes)
    assert [e["class_accuracy"] for e in expert.episodes] == [1.0] * len(WALLED)
    assert not any(e["success"] for e in expert.episodes)


def test_on_the_paper_maps_every_step_counts():
    """The expert's map holds only walls it saw and a paper map's free space is
    connected, so it always has a path: on the interpolation set every step counts and
    ``class_accuracy`` is ``agree_steps / steps`` as before the rule was written down."""
    torch.manual_seed(0)
    s = eval_set("interp")
    result = evaluate(make_policy("ff", hidden=16), s.maps, s.max_steps)
    assert all(e["scored_steps"] == e["steps"] for e in result.episodes)
    assert [e["class_accuracy"] for e in result.episodes] == [
        e["agree_steps"] / e["steps"] for e in result.episodes
    ]
    assert len({e["class_accuracy"] for e in result.episodes}) > 3  # not a trivial policy


def test_se2_validation_and_evaluation_give_the_same_success_and_accuracy():
    maps = [MapSpec("cul_de_sac", 4, 0), MapSpec("parallel_walls", 4, 90)]
    straight = TensorDictModule(lambda obs: torch.zeros(obs.shape[0], dtype=torch.int64),
                                ["observation"], ["action"])
    val = SE2Validation(maps, action="primitives", max_steps=100)(straight)
    result = evaluate_se2(straight, maps, 100, action="primitives")
    eps = result.episodes
    assert val["success"] == pytest.approx(np.mean([e["success"] for e in eps]))
    agree, scored = [e["agree_steps"] for e in eps], [e["scored_steps"] for e in eps]
    assert val["accuracy_steps"] == pytest.approx(sum(agree) / sum(scored))
    assert val["accuracy_episodes"] == pytest.approx(np.nanmean([e["agreement"] for e in eps]))
    assert result.summary()["agreement_steps"] == pytest.approx(val["accuracy_steps"])
    assert 0 < val["accuracy_steps"] < 1


def test_rollout_accuracies_under_both_weightings_by_hand():
    run = Rollout(
        success=np.array([True, False, False]),
        collision=np.array([False, True, False]),
        truncated=np.array([False, False, True]),
        steps=np.array([4, 10, 3]),
        scored_steps=np.array([4, 6, 0]),
        agree_steps=np.array([4, 3, 0]),
    )
    np.testing.assert_array_equal(run.accuracy(), [1.0, 0.5, np.nan])
    assert run.accuracy_steps == pytest.approx(7 / 10)
    assert run.accuracy_episodes == pytest.approx(0.75)  # the episode with nothing counted is left out
    both = Rollout.concat([run, run])
    assert both.steps.tolist() == [4, 10, 3, 4, 10, 3] and both.accuracy_steps == run.accuracy_steps
    assert math.isnan(accuracy_steps([0], [0])) and math.isnan(accuracy_episodes([0], [0]))
    assert run.scores() == pytest.approx(
        {"success": 1 / 3, "accuracy": 0.7, "accuracy_steps": 0.7, "accuracy_episodes": 0.75})
    # nothing counted: the ranked "accuracy" is 0.0, the named weightings say NaN
    none = Rollout.concat([Rollout(*(getattr(run, f)[2:] for f in Rollout.__dataclass_fields__))])
    scores = none.scores()
    assert scores["accuracy"] == 0.0 and math.isnan(scores["accuracy_steps"])
    assert math.isnan(scores["accuracy_episodes"])


def test_only_running_envs_step_and_later_episodes_never_start():
    """A finished env stays where its episode ended (partial steps): its step count and
    position do not move while the others run on."""
    maps = [MapSpec("parallel_walls", 3, 0), MapSpec("cul_de_sac", 9, 0)]
    env = _env(maps, 200)
    last = {}

    def record(td, active):
        last["count"] = td.get(("next", "step_count")).reshape(-1).clone()

    with torch.no_grad():
        run = rollout_episodes(env, ExpertPolicy(), 200, on_step=record)
    assert run.success.tolist() == [True, True] and run.steps[0] < run.steps[1]
    assert last["count"].tolist() == run.steps.tolist()


def test_the_primitive_sits_below_every_wing_and_the_trainers_do_not_import_evaluation():
    """The import chain runs one way: ``_rollout`` imports no memnav_rl module, and no
    trainer module imports ``memnav_rl.evaluation``."""
    root = Path(memnav_rl.__file__).parent

    def imports(path):
        names = []
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names.append(node.module)
            elif isinstance(node, ast.Import):
                names += [a.name for a in node.names]
        return names

    assert not [n for n in imports(root / "_rollout.py") if n.startswith("memnav_rl")]
    for path in (root / "trainers").glob("*.py"):
        assert not [n for n in imports(path) if n.startswith("memnav_rl.evaluation")], path


def _outcome(last_reward):
    return "success" if last_reward > 0 else "collision" if last_reward < 0 else "truncated"


def test_success_collision_and_truncation_match_independent_runs():
    """Each episode's outcome and length equal those of TorchRL's own ``env.rollout`` of
    its map alone: the goal (+1) is a success, a wall (-1) a collision, neither within the
    limit a truncation; the three are exclusive. The walker reaches the goal in 12 steps
    on the first map, so a limit of 10 truncates it; each outcome occurs."""
    policy, outcomes = _script(), set()
    for max_steps in (MAX_STEPS, 10):
        with torch.no_grad():
            run = rollout_episodes(_env(MAPS, max_steps), policy, max_steps)
        expected, lengths = [], []
        for spec in MAPS:
            actions, _, _, last_reward = _alone(spec, policy, max_steps)
            expected.append(_outcome(last_reward))
            lengths.append(len(actions))
        flags = np.stack([run.success, run.collision, run.truncated], 1)
        assert flags.sum(1).tolist() == [1] * len(MAPS)
        assert [("success", "collision", "truncated")[int(np.argmax(row))] for row in flags] == expected
        assert run.steps.tolist() == lengths
        outcomes |= set(expected)
    assert outcomes == {"success", "collision", "truncated"}


class _NestedOutputs(TensorDictModuleBase):
    """The scripted walker, also writing a sub-tensordict two levels deep under a tuple key
    (``("aux", "memo")``: ``"t"`` and ``("inner", "u")``), one under a plain key
    (``"flat"``) and declaring an output it never writes."""

    def __init__(self):
        super().__init__()
        self.script = _Script([1, 1, 2, 0, 1, 3, 1])
        self.in_keys = ["step_count"]
        self.out_keys = ["action", ("aux", "memo"), "flat", "never_written"]

    def forward(self, td):
        t = td.get("step_count").reshape(-1)
        td.set("action", self.script(t))
        memo = TensorDict({"t": t.clone(), ("inner", "u"): 2 * t + 1}, batch_size=td.batch_size)
        td.set(("aux", "memo"), memo)
        td.set("flat", TensorDict({"v": t + 5}, batch_size=td.batch_size))
        return td


def _plain_walker(td):
    """A plain callable (no ``in_keys`` / ``out_keys``) writing a nested output."""
    t = td.get("step_count").reshape(-1)
    td.set("action", _Script([1, 1, 2, 0, 1, 3, 1])(t))
    td.set(("aux", "t"), 3 * t)
    return td


@pytest.mark.parametrize("policy, keys", [
    (_NestedOutputs(),
     ["action", ("aux", "memo", "t"), ("aux", "memo", "inner", "u"), ("flat", "v")]),
    (_plain_walker, ["action", ("aux", "t")]),
])
def test_calling_the_policy_on_the_running_envs_only_changes_nothing(policy, keys):
    """``active_only`` (the policy sees the running envs only, its outputs are scattered
    back) gives the rollout of the plain loop, and every output of every running env at
    every step is the same, nested outputs included."""
    runs, seen = [], []
    for active_only in (False, True):
        trace = []

        def record(td, active, trace=trace):
            trace.append([td.get(k)[active].clone() for k in keys])

        with torch.no_grad():
            runs.append(rollout_episodes(_env(MAPS, MAX_STEPS), policy, MAX_STEPS,
                                         on_step=record, active_only=active_only))
        seen.append(trace)
    for field in Rollout.__dataclass_fields__:
        np.testing.assert_array_equal(getattr(runs[0], field), getattr(runs[1], field))
    assert len(set(runs[0].steps.tolist())) > 2  # episodes end at different steps
    assert len(seen[0]) == len(seen[1]) == runs[0].steps.max()
    for step_plain, step_active in zip(*seen):
        for a, b in zip(step_plain, step_active):
            assert torch.equal(a, b)


def test_a_policy_reading_a_key_the_env_lacks_is_refused_with_its_name():
    reads = TensorDictModule(lambda o, x: torch.zeros(o.shape[0], dtype=torch.int64),
                             ["observation", "not_a_key"], ["action"])
    with pytest.raises(ValueError, match=r"policy reads keys the env does not provide: \['not_a_key'\]"):
        rollout_episodes(_env(PAPER_MAPS[:1], 10), reads, 10)


def test_the_key_check_reads_nested_keys_and_one_element_tuples():
    td = TensorDict({"observation": torch.zeros(2, 3), "aux": {"memo": torch.zeros(2)}}, [2])

    def reading(*keys):
        return SimpleNamespace(in_keys=list(keys))

    assert _missing_in_keys(reading(("observation",), ("aux", "memo"), "aux"), td) == []
    assert _missing_in_keys(reading("observation", ("aux", "gone"), "lidar"), td) == [
        ("aux", "gone"), "lidar"]
    assert _missing_in_keys(lambda td: td, td) == []  # a plain callable declares nothing


def test_an_env_without_the_reachability_key_counts_every_running_step():
    env = GridNavEnv(MAPS, batch_size=[len(MAPS)], max_steps=MAX_STEPS, seed=0, sampling="cycle")
    with torch.no_grad():
        run = rollout_episodes(env, _script(), MAX_STEPS,
                               agree=lambda td: td.get("action").reshape(-1) == 1)
    assert run.scored_steps.tolist() == run.steps.tolist()
    # agreement = the steps whose action was 1: the script's 1s up to each episode's end
    script = np.array([1, 1, 2, 0, 1, 3, 1])
    ones = [int((script[np.minimum(np.arange(n), len(script) - 1)] == 1).sum()) for n in run.steps]
    assert run.agree_steps.tolist() == ones


def test_one_counted_step_is_an_accuracy_and_no_count_warns():
    """A single counted step is enough for an accuracy (1/1, 0/1); an episode with none is
    NaN without numpy's division or empty-mean warnings."""
    assert accuracy_steps([1], [1]) == 1.0 and accuracy_steps([0, 0], [0, 1]) == 0.0
    np.testing.assert_array_equal(episode_accuracy([1, 0, 0], [1, 1, 0]), [1.0, 0.0, np.nan])
    assert accuracy_episodes([1, 0], [1, 0]) == 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert math.isnan(accuracy_episodes([0, 0], [0, 0]))
        assert np.isnan(episode_accuracy([0], [0])).all()
        assert math.isnan(accuracy_steps([0], [0]))


class _RowsAndKeys(torch.nn.Module):
    """The toward-goal walker, recording per call its rows and the keys it was given."""

    in_keys, out_keys = ["position", "goal"], ["action"]

    def __init__(self):
        super().__init__()
        self.calls = []

    def forward(self, td):
        from reference import toward_goal_action

        self.calls.append((int(td.batch_size[0]), set(td.keys(True, True))))
        return td.set("action", toward_goal_action(td["position"], td["goal"]))


def test_the_running_envs_only_call_gathers_their_rows_and_the_policy_s_in_keys_only():
    # The hand-worked episodes of tests/test_async_dagger.py: the toward-goal walker ends
    # them after 8, 10, 10 and 12 steps. With active_only the policy gets the env's whole td
    # while every env runs (8 steps), then the 3 running rows for 2 steps and 1 for 2,
    # holding only its in_keys; by default (the plain loop) the whole td at all 12 steps.
    maps = [MapSpec("parallel_walls", 3, 0), MapSpec("cul_de_sac", 7, 180),
            MapSpec("parallel_walls", 5, 90), MapSpec("cul_de_sac", 9, 270)]
    gathered, plain = _RowsAndKeys(), _RowsAndKeys()
    with torch.no_grad():
        a = rollout_episodes(_env(maps, 100), gathered, 100, active_only=True)
        b = rollout_episodes(_env(maps, 100), plain, 100)
    assert [rows for rows, _ in gathered.calls] == [4] * 8 + [3] * 2 + [1] * 2
    assert [rows for rows, _ in plain.calls] == [4] * 12
    assert all({"lidar", "expert_action", "position", "goal"} <= keys
               for _, keys in gathered.calls[:8] + plain.calls)
    assert all(keys == {"position", "goal"} for _, keys in gathered.calls[8:])
    assert a.steps.tolist() == b.steps.tolist() == [8, 10, 10, 12]
