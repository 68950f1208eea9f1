"""Every example runs (in its --quick mode) as a script."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sb3_mbrl import zoo_registry

REPO = Path(__file__).resolve().parents[1]
# example -> the algorithm it needs (None: only what is merged already)
EXAMPLES = {
    "mbpo_custom_env.py": None,
    "td3_with_model_blocks.py": None,
    "pets_custom_reward.py": "pets",
    "dynaq_maze.py": "dyna_q",
}


def test_every_example_is_tested():
    assert sorted(p.name for p in (REPO / "examples").glob("*.py")) == sorted(EXAMPLES)


@pytest.mark.parametrize("example", sorted(EXAMPLES))
def test_example_runs(example, tmp_path):
    algo = EXAMPLES[example]
    if algo is not None and zoo_registry.ZOO_BY_NAME[algo].load() is None:
        pytest.skip(f"{example} needs {zoo_registry.ZOO_BY_NAME[algo].import_path}, not importable yet (not merged)")
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1",
               SB3_MBRL_QUICK="1")
    result = subprocess.run([sys.executable, str(REPO / "examples" / example), "--quick"], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, f"{example} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    assert result.stdout.strip(), f"{example} printed nothing"
