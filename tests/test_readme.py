"""The README's Python example runs, and its quick start names the real commands."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run() -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)


def test_quick_start_is_two_commands_install_run_and_test() -> None:
    text = README.read_text()
    quick = re.search(r"## Quick start\n\n```bash\n(.*?)```", text, flags=re.S)
    assert quick
    lines = [ln for ln in quick.group(1).splitlines() if ln.strip()]
    assert len(lines) == 2
    assert "pip install torch==2.13.0" in lines[0] and "diffsub compare" in lines[0]
    assert "pytest" in lines[1]
    ci = (README.parent / ".ci" / "run").read_text()
    assert lines[1].strip() in ci  # CI runs the README's test command
