"""Every example the docs mark runnable runs as written, so a page cannot drift from the program.

A fenced block is marked by a word after its language: ```` ```python test ```` is a pytest file
of its own (run with the installed plugins, as a lab's suite runs it), ```` ```python run ```` a
script, ```` ```sh run ```` a bash script run from the repository root. Python examples run in a
fresh folder, with this interpreter; shell examples find this environment's `rig` first on PATH.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FENCE = re.compile(r"^```(python|sh|bash)[ \t]+(test|run)[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _examples() -> list:
    out = []
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        for m in FENCE.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            out.append(pytest.param(m.group(1), m.group(2), m.group(3),
                                    id=f"{page.relative_to(ROOT)}:{line}"))  # fmt: skip
    return out


EXAMPLES = _examples()


def test_the_docs_mark_their_runnable_examples():
    pages = {p.id.split(":")[0] for p in EXAMPLES}
    assert {"docs/mock-rig.md", "docs/testing.md"} <= pages, pages
    assert len(EXAMPLES) >= 4, [p.id for p in EXAMPLES]


@pytest.mark.parametrize(("language", "how", "code"), EXAMPLES)
def test_a_documented_example_runs_as_written(language, how, code, tmp_path):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    cwd = tmp_path
    if language == "python":
        script = tmp_path / ("test_example.py" if how == "test" else "example.py")
        script.write_text(code, encoding="utf-8")
        cmd = [sys.executable, *(("-m", "pytest", "-q", "-p", "no:cacheprovider")
                                 if how == "test" else ()), str(script)]  # fmt: skip
    else:
        cmd, cwd = ["bash", "-euo", "pipefail", "-c", code], ROOT
    r = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
