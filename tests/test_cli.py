"""The `ffan` command: pictures are written, user errors exit 2 with one line."""

import subprocess
import sys

import pytest

from ffan_jax.cli import main


def test_render_fold_writes_png(tmp_path):
    out = tmp_path / "fold.png"
    assert main(["render-fold", "--out", str(out), "--grid", "12"]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_user_error_is_one_line_without_traceback(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ffan_jax.cli",
            "render-fold",
            "--grid",
            "2",
            "--out",
            str(tmp_path / "x.png"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "grid must be >= 3" in proc.stderr


def test_unknown_subcommand_exits_nonzero():
    with pytest.raises(SystemExit) as e:
        main(["no-such-command"])
    assert e.value.code != 0
