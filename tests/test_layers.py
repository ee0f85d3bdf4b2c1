"""The package's import layers (pyproject's [tool.importlinter], docs/architecture.md): the
tree keeps them, and an upward import, even one inside a function, breaks the check."""

import os
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LINT = os.path.join(os.path.dirname(sys.executable), "lint-imports")


def _lint(tree: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": tree}
    return subprocess.run(
        [LINT, "--config", os.path.join(tree, "pyproject.toml")],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_package_keeps_its_layers():
    proc = _lint(ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "1 kept, 0 broken" in proc.stdout


def test_an_upward_import_breaks_the_layer_check(tmp_path):
    tree = str(tmp_path)
    shutil.copytree(os.path.join(ROOT, "ffan_jax"), os.path.join(tree, "ffan_jax"))
    shutil.copy(os.path.join(ROOT, "pyproject.toml"), tree)
    with open(os.path.join(tree, "ffan_jax", "sim", "folds.py"), "a") as f:
        f.write(
            "\n\ndef _upward():\n"
            "    from ffan_jax.train import trainer  # the simulator importing training\n\n"
            "    return trainer\n"
        )
    proc = _lint(tree)
    assert proc.returncode != 0
    assert "ffan_jax.sim is not allowed to import ffan_jax.train" in proc.stdout
    assert "ffan_jax.sim.folds -> ffan_jax.train.trainer" in proc.stdout
