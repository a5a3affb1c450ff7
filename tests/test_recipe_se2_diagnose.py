"""recipes/se2_diagnose.py: label statistics against a hand count, and the reported
held-out accuracy against a step-by-step run of the fitted policy."""

import argparse

import se2_diagnose
import torch

from memnav_rl.modules import window_state_layout


def _count(labels, starts, counted):
    """Changes, A-B-A flips and straight labels, counted one episode at a time."""
    pairs = changes = triples = flips = steps = straight = 0
    for row, start, ok in zip(labels, starts, counted):
        episodes, current = [], []
        for label, s, c in zip(row, start, ok):
            if s and current:
                episodes.append(current)
                current = []
            current.append((label, c))
        episodes.append(current)
        for ep in episodes:
            for t, (label, c) in enumerate(ep):
                steps += c
                straight += c and label == se2_diagnose.STRAIGHT
                if t >= 1 and c and ep[t - 1][1]:
                    pairs += 1
                    changes += label != ep[t - 1][0]
                if t >= 2 and c and ep[t - 1][1] and ep[t - 2][1]:
                    triples += 1
                    flips += label == ep[t - 2][0] and label != ep[t - 1][0]
    return steps, pairs, triples, changes, flips, straight


def test_label_statistics_match_a_count_by_episode():
    labels = [[0, 1, 0, 1, 1, 2, 2, 0, 3, 0],
              [3, 3, 0, 3, 0, 0, 1, 1, 1, 0]]
    starts = [[1, 0, 0, 0, 1, 0, 0, 0, 0, 0],
              [1, 0, 0, 0, 0, 0, 1, 0, 0, 0]]
    counted = [[1, 1, 1, 1, 1, 1, 1, 1, 1, 1],
               [1, 1, 1, 1, 0, 1, 1, 1, 1, 1]]
    stats = se2_diagnose.label_stats(torch.tensor(labels), torch.tensor(starts).bool(),
                                     torch.tensor(counted).bool())
    steps, pairs, triples, changes, flips, straight = _count(labels, starts, counted)
    # by hand, with "straight" = 0: row 0 is the episodes 0 1 0 1 | 1 2 2 0 3 0 (8 pairs,
    # 7 changes; 6 triples, flips 010, 101, 030; four 0s); row 1 is 3 3 0 3 [0] 0 | 1 1 1 0
    # with step 4 not counted (6 pairs, 3 changes; 4 triples, flip 303; three counted 0s)
    assert se2_diagnose.STRAIGHT == 0
    assert (steps, pairs, triples) == (19, 14, 10)
    assert (changes, flips, straight) == (10, 4, 7)
    assert stats["steps"] == steps and stats["pairs"] == pairs and stats["triples"] == triples
    assert stats["change"] == changes / pairs
    assert stats["flip"] == flips / triples
    assert stats["straight"] == straight / steps


def _stepwise_greedy(policy, data):
    """The greedy primitive ``[S, N]`` of ``policy`` along ``data``'s streams, one step at
    a time, its state carried by hand and zeroed where an episode starts."""
    layout = window_state_layout(policy)
    streams = data.batch_size[0]
    state = [torch.zeros(streams, *e.shape) for e in layout]
    greedy = []
    policy.eval()
    with torch.no_grad():
        for t in range(data.batch_size[1]):
            td = data[:, t].clone()
            start = td["is_init"].reshape(streams)
            for entry, value in zip(layout, state):
                td.set(entry.key, torch.where(start.reshape(-1, *[1] * len(entry.shape)),
                                              torch.zeros_like(value), value))
            out = policy(td)
            state = [out.get(("next", *e.key)) for e in layout]
            greedy.append(out["logits"].argmax(-1))
    return torch.stack(greedy, dim=1)


def _stepwise_accuracy(policy, data):
    valid = data["expert_reachable"].reshape(data.batch_size)
    hit = (_stepwise_greedy(policy, data) == data["expert_primitive"]) & valid
    return int(hit.sum()), int(valid.sum())


def test_label_accuracy_carries_the_state_through_each_stream():
    # weights scaled up so that the state moves the greedy primitive; labelled with the
    # policy's own step-by-step choices, every counted step must match, across the chunk
    # boundaries (7 steps) and the episode starts inside the streams
    _, held = se2_diagnose.split_maps([6, 14])
    data = se2_diagnose.collect("lattice", held, 180, 3, 1, sampling="cycle")
    assert int(data["is_init"][:, 1:].sum()) >= 1  # an episode starts inside a stream
    for arch in ("lstm", "dnc"):
        policy = se2_diagnose.build_policy(arch, 16, 0)
        with torch.no_grad():
            for p in policy.parameters():
                p.mul_(4)
        own = data.clone()
        own.set("expert_primitive", _stepwise_greedy(policy, data))
        counted = int(data["expert_reachable"].sum())
        assert se2_diagnose.label_accuracy(policy, own, chunk=7) == (counted, counted)
        # and against the expert's labels, the same count as step by step
        assert se2_diagnose.label_accuracy(policy, data, chunk=7) == _stepwise_accuracy(
            policy, data)


def test_the_reported_accuracy_and_statistics_are_those_of_the_held_out_data(tmp_path):
    args = se2_diagnose.parser().parse_args([
        "--experts", "lattice", "--archs", "ff", "lstm", "--frames", "160", "--streams", "4",
        "--held-out-frames", "180", "--held-out-streams", "3", "--updates", "12",
        "--hidden", "16", "--goal-steps", "20", "--eval-maps", "1", "--out", str(tmp_path),
    ])
    args.argv = []
    keep = {}
    fits, labels = se2_diagnose.diagnose(args, keep=keep)
    held = keep["lattice"]["held-out"]
    assert held.batch_size == torch.Size([3, 60])
    # the expert drove: every executed primitive is its label
    assert bool((held["action"] == held["expert_primitive"]).all())
    for row in fits:
        correct, counted = _stepwise_accuracy(keep["lattice", row["arch"]], held)
        assert counted > 0
        assert (row["held_out_correct"], row["held_out_counted"]) == (correct, counted)
        assert row["held_out_accuracy"] == correct / counted
        assert 0.0 <= row["success_cul_de_sac"] <= 1.0
    stats = {r["data"]: r for r in labels}
    reach = held["expert_reachable"].reshape(3, 60)
    steps, pairs, triples, changes, flips, straight = _count(
        held["expert_primitive"].tolist(), held["is_init"].reshape(3, 60).tolist(),
        reach.tolist())
    row = stats["held-out"]
    assert (row["steps"], row["pairs"], row["triples"]) == (steps, pairs, triples)
    assert row["change"] == changes / pairs and row["flip"] == flips / triples
    assert row["straight"] == straight / steps
    text = se2_diagnose.report(fits, labels, args)
    assert "| lattice | LSTM |" in text and "| lattice | held-out |" in text
    assert (tmp_path / "closed_loop_lattice_lstm.json").exists()


def test_held_out_lengths_outside_the_family_are_refused():
    try:
        se2_diagnose.split_maps([7])
    except ValueError as err:
        assert "--held-out-lengths [7]" in str(err)
    else:
        raise AssertionError("length 7 is not a training-family length")
    fit, held = se2_diagnose.split_maps([6, 14])
    assert len(fit) == 64 and len(held) == 16
    assert {m.length for m in held} == {6, 14} and not {m.length for m in fit} & {6, 14}
    assert isinstance(se2_diagnose.parser().parse_args([]), argparse.Namespace)
