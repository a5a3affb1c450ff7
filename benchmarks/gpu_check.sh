#!/usr/bin/env bash
# The GPU checks of docs/scaling.md ("A GPU"), for a session that has a CUDA device (at
# most about 8 minutes: every step has its own time limit, 470 s in all).
#
#   bash benchmarks/gpu_check.sh            # PYTHON=... to pick another interpreter
#
# 1. the CUDA-marked tests: torch planner == numba planner on cuda (random worlds, every
#    train and interp map under a 30%-random driver), and env + lidar + expert + DNC policy
#    with every tensor on cuda and no host copy in the step path;
# 2. env + lidar steps/s at B = 65,536 (the goal of docs/scaling.md: >= 1,000,000), the lidar read from
#    the per-cell observation table (the env's default for these maps) and traced per step;
# 3. labelled steps/s (env + lidar + torch planner + 30%-random driver) at B = 65,536
#    (the goal of docs/scaling.md: >= 250,000);
# 4. the policies' step on cuda (forward + backward of a [B, T] batch, and one collection
#    step), for reference.
# It stops at the first failure. Without a CUDA device it says so and exits 2: no figure
# is printed, none is to be estimated.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${PYTHON:-}" ]; then
    if [ -x .venv/bin/python ]; then PYTHON=.venv/bin/python; else PYTHON=python; fi
fi
if ! "$PYTHON" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "gpu_check: no CUDA device visible to torch; nothing measured" >&2
    exit 2
fi
"$PYTHON" -c "import torch; p = torch.cuda.get_device_properties(0); \
print(f'device: {p.name}, {p.total_memory / 2**30:.0f} GiB, torch {torch.__version__}')"
export MEMNAV_TEST_THREADS=1
start=$SECONDS

echo "== 1. CUDA tests"
timeout 120 "$PYTHON" -m pytest -q -p no:cacheprovider -rs tests/test_wavefront.py -k cuda

echo "== 2. env + lidar, B = 65,536 (target >= 1,000,000 steps/s)"
for cache in auto off; do
    timeout 90 "$PYTHON" benchmarks/env_throughput.py --device cuda --batch 65536 \
        --max-iters 50 --repeats 2 --lidar-cache "$cache"
done

echo "== 3. labelled steps, torch planner, B = 65,536 (target >= 250,000 steps/s)"
timeout 120 "$PYTHON" benchmarks/expert_throughput.py --device cuda --planner torch \
    --batch 65536 --steps 40 --repeats 2

echo "== 4. policy step on cuda"
timeout 50 "$PYTHON" benchmarks/policy_step.py --device cuda --archs lstm dnc \
    --batch 1024 --iters 5 --repeats 2

echo "gpu_check: done in $((SECONDS - start)) s"
