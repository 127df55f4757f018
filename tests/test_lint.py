"""ruff over the sources, tests and benchmarks (rules in ruff.toml): the lint step of `./plen test`."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHECKED = ("ros2_ws/src", "tests", "benchmarks")


def ruff(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    """``ruff check`` with the repository's settings, from the venv's ruff (requirements.txt pins it)."""
    return subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "--output-format", "concise", *args],
                          cwd=cwd, capture_output=True, text=True, timeout=120)


def test_ruff_is_clean():
    result = ruff(*CHECKED)
    assert result.returncode == 0, f"ruff check {' '.join(CHECKED)}:\n{result.stdout}{result.stderr}"
    assert "All checks passed" in result.stdout


def test_ruff_would_report_a_violation(tmp_path):
    """The check can fail: the same settings flag an unused import, a long line and a missing docstring."""
    probe = tmp_path / "probe.py"
    probe.write_text("import os\n\n\ndef public():\n    return '" + "x" * 120 + "'\n")
    result = ruff("--config", str(REPO / "ruff.toml"), str(probe))
    assert result.returncode == 1
    for code in ("F401", "E501", "D103"):
        assert code in result.stdout, result.stdout
