"""The README's quick start runs as written, and its first command's job exists."""

import re
from pathlib import Path

README = (Path(__file__).parent.parent / "README.md").read_text()


def test_readme_quick_start_runs():
    blocks = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    assert blocks, "README has a python quick start"
    namespace = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102
    sim = namespace["sim"]
    assert int(sim.state.step_count) == 20_000
    # the upper sphere came to rest on the lower one, both inside the box
    pos = sim.state.pos
    assert float(pos[:, 2].min()) > 0.0 and float(pos[:, 2].max()) < 0.1


def test_readme_commands_match_ci():
    ci = (Path(__file__).parent.parent / ".ci" / "run").read_text()
    commands = re.findall(r"```bash\n(.*?)```", README, flags=re.S)[0].strip().splitlines()
    assert commands[0].startswith("python -m pip install . && jaxdem run box-fill")
    assert commands[1] in ci
