"""Speed of the VC-dimension estimate (paper §VI, Table II) at the paper's size.

Times the whole `estimate_vc` on N = 2,180 synthetic 128-d features with 4 classes (the
paper's 492/588/600/500 actions), its parts (the enclosing ball, each one-vs-all SVM), one
SVM on wide features (D = 4,096, N = 50) and one on real-scale features (N(0, 100²),
N = 2,000, D = 128, random labels), and, in the same run, the naive dense ProxQP solve of
the enclosing-ball QP over all N points.
The features imitate a network's last layer: ReLU of class centres plus a shared low-rank
component and noise; two classes are aliased with others on a few percent of their samples
(identical features, different action, as a memory-less network sees a cul-de-sac), so
their SVMs are not separable.

Usage: python benchmarks/vc_speed.py [--repeats 5] [--no-dense] [--seed 0]
Prints markdown tables.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import qpsolvers

from memnav_rl.evaluation.generalization.enclosing_ball import min_enclosing_ball
from memnav_rl.evaluation.generalization.svm import linear_svm
from memnav_rl.evaluation.generalization.vc import estimate_vc

COUNTS = (492, 588, 600, 500)  # paper Table II: down, right, up, left


def network_like_features(
    dim: int = 128, seed: int = 0, alias: tuple[float, ...] = (0.06, 0.0, 0.0, 0.06)
) -> tuple[np.ndarray, np.ndarray]:
    """(features [N, dim] float32, labels [N] int64) with N = sum(COUNTS)."""
    rng = np.random.default_rng(seed)
    labels = rng.permutation(np.repeat(np.arange(4), COUNTS))
    centres = rng.normal(size=(4, dim)) * np.array([0.9, 0.6, 0.6, 0.9])[:, None]
    basis = rng.normal(size=(dim, 12)) / np.sqrt(12)
    latent = rng.normal(size=(labels.size, 12))
    pre = centres[labels] + latent @ basis.T + 0.4 * rng.normal(size=(labels.size, dim))
    features = np.maximum(pre, 0.0) * 2.0
    for k, fraction in enumerate(alias):  # copy other classes' features onto class k
        members = np.flatnonzero(labels == k)
        others = np.flatnonzero(labels != k)
        chosen = rng.choice(members, int(fraction * members.size), replace=False)
        features[chosen] = features[rng.choice(others, chosen.size, replace=False)]
    return features.astype(np.float32), labels.astype(np.int64)


def _naive_dense_radius(points: np.ndarray) -> float:
    """R from the paper's QP over all N points, solved once by ProxQP with no tricks."""
    c = points.astype(np.float64)
    gram = c @ c.T
    n = len(c)
    p = qpsolvers.solve_qp(
        2.0 * gram,
        -np.diag(gram).copy(),
        A=np.ones((1, n)),
        b=np.ones(1),
        lb=np.zeros(n),
        solver="proxqp",
        eps_abs=1e-9,
        eps_rel=0.0,
    )
    return float(np.sqrt(-(p @ gram @ p - np.diag(gram) @ p)))


def _best(fn, repeats: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="best of this many runs")
    parser.add_argument("--no-dense", action="store_true", help="skip the dense QP (slow)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    features, labels = network_like_features(seed=args.seed)
    n, dim = features.shape
    estimate_vc(features, labels)  # warm-up (imports, BLAS)

    t_total, est = _best(lambda: estimate_vc(features, labels), args.repeats)
    t_ball, ball = _best(lambda: min_enclosing_ball(features), args.repeats)
    x = features.astype(np.float64) - ball.center
    t_svm = []
    for k in range(4):
        y = np.where(labels == k, 1, -1)
        t_svm.append(_best(lambda y=y: linear_svm(x, y), args.repeats)[0])

    print(f"## estimate_vc speed: N = {n}, D = {dim}, 4 classes (best of {args.repeats})\n")
    print("| step | time (s) | result |")
    print("|---|---|---|")
    print(f"| **estimate_vc, whole** | **{t_total:.3f}** | R = {est.radius:.6f} |")
    print(
        f"| enclosing ball, working set | {t_ball:.3f} | R = {ball.radius:.9f}, "
        f"{ball.support.size} support points, gap {ball.gap:.1e} |"
    )
    for row, t in zip(est.classes, t_svm):
        print(
            f"| SVM {row.name} vs rest | {t:.3f} | margin {row.margin:.4f}, nSV {row.n_support}, "
            f"err {row.train_error:.1f} % |"
        )
    # Wide features (D > N): solved in the N coordinates of the points; the solve in the D
    # coordinates it replaced took 14-33 s here (docs/vc.md, "Linear SVM", "Speed").
    rng = np.random.default_rng(args.seed)
    wide = np.maximum(rng.normal(size=(50, 4096)), 0.0)
    wide_y = np.where(rng.random(50) < 0.3, 1, -1)
    t_wide, wide_svm = _best(lambda: linear_svm(wide, wide_y), args.repeats)
    print(
        f"| SVM, D = 4,096, N = 50 (ReLU features) | {t_wide:.3f} | margin "
        f"{wide_svm.margin:.4f}, nSV {wide_svm.n_support} |"
    )
    # Real-scale features: N(0, 100²), random labels; ProxQP on the unscaled dual failed on
    # them ("ProxQP returned no solution", docs/vc.md "Linear SVM").
    big = rng.normal(size=(2000, 128)) * 100.0
    big_y = np.where(rng.random(2000) < 0.5, 1, -1)
    t_big, big_svm = _best(lambda: linear_svm(big, big_y), args.repeats)
    print(
        f"| SVM, N(0, 100²) features, N = 2,000, D = 128, random labels | {t_big:.3f} | "
        f"margin {big_svm.margin:.4f}, nSV {big_svm.n_support}, "
        f"err {100 * big_svm.train_error:.1f} % |"
    )
    if not args.no_dense:
        t_dense, dense = _best(lambda: min_enclosing_ball(features, method="dense"), 1)
        print(
            f"| enclosing ball, dense QP over all N (once) | {t_dense:.3f} | "
            f"R = {dense.radius:.9f}, relative difference "
            f"{abs(dense.radius / ball.radius - 1):.1e} |"
        )
        t_naive, naive_radius = _best(lambda: _naive_dense_radius(features), 1)
        print(
            f"| naive dense QP as written in the paper (qpsolvers + ProxQP, default threads, "
            f"eps_abs 1e-9, once) | {t_naive:.3f} | R = {naive_radius:.9f} |"
        )
    print()
    print(est.table("synthetic"))


if __name__ == "__main__":
    main()
