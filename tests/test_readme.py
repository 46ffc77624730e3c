"""The README's first python block runs as written (the library example)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def first_python_block() -> str:
    text = (ROOT / "README.md").read_text()
    match = re.search(r"^```python\n(.*?)^```", text, re.S | re.M)
    assert match, "README.md has no ```python block"
    return match.group(1)


def test_the_readme_example_runs_and_flies_the_loop(tmp_path):
    script = tmp_path / "readme_example.py"
    script.write_text(first_python_block())
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    plan_line = re.search(r"plan: (\w+), cost ([\d.]+)", done.stdout)
    assert plan_line and plan_line.group(1) == "converged", done.stdout
    assert abs(float(plan_line.group(2)) - 2117.97) < 0.01  # the loop optimum
    rmse = float(re.search(r"RMSE ([\d.]+) m", done.stdout).group(1))
    assert rmse < 1.0, done.stdout  # the loop is flown under the report's pushes
    assert "100% of ticks converged" in done.stdout, done.stdout
