"""What a training run imports at start-up: `import memnav_rl` and the recipe's builders
(``recipes/utils.py``) leave out the QP solver stack of the VC estimate (qpsolvers, SciPy's
optimize, linalg and sparse), which only the estimate itself loads; checked in a fresh
interpreter, since this test session has imported them already."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFERRED = ("qpsolvers", "scipy.optimize", "scipy.linalg", "scipy.sparse")


def _loaded_after(code: str) -> list[str]:
    check = f"import sys; sys.path.insert(0, {str(ROOT / 'recipes')!r}); {code}; " \
            f"print([m for m in {DEFERRED!r} if m in sys.modules])"
    done = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True,
                          timeout=300, check=False, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return eval(done.stdout.strip().splitlines()[-1])


def test_the_package_and_the_recipe_builders_do_not_import_the_qp_solvers():
    assert _loaded_after("import memnav_rl, utils, se2_utils") == []


def test_the_vc_estimate_still_loads_them_when_it_solves():
    # the control: the same check sees them once an enclosing ball is solved
    code = ("import numpy as np; from memnav_rl.evaluation import min_enclosing_ball; "
            "b = min_enclosing_ball(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 1.0]])); "
            "assert abs(b.radius - 1.0) < 1e-6, b.radius")
    assert "qpsolvers" in _loaded_after(code)
