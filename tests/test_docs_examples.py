"""Every ```python block of docs/*.md runs (the blocks of one page share a namespace).

Signature summaries are fenced as ```text and are not run. The README's block
runs in tests/test_readme.py.
"""

import re
from pathlib import Path

import pytest

DOCS = sorted((Path(__file__).parent.parent / "docs").glob("*.md"))
# an ensemble and a sweep compile two more programs: the slow job
SLOW = {"gradients.md"}


def _blocks(path):
    return re.findall(r"^```python\n(.*?)^```$", path.read_text(), flags=re.S | re.M)


PAGES = [
    pytest.param(p, id=p.name, marks=[pytest.mark.slow] if p.name in SLOW else [])
    for p in DOCS
    if _blocks(p)
]


@pytest.mark.parametrize("path", PAGES)
def test_docs_examples_run(path, tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    monkeypatch.chdir(tmp_path)  # examples may write output folders
    namespace = {"__name__": "__docs__"}
    for k, code in enumerate(_blocks(path)):
        exec(compile(code, f"{path.name}[block {k}]", "exec"), namespace)


def test_every_page_with_code_is_checked():
    assert {p.values[0].name for p in PAGES} >= {"api.md", "gravity.md", "parameters.md"}
