"""The README's "Add FlowDec to your agent" example runs as written."""

import re
from pathlib import Path

import numpy as np

import flowdec

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text()
    section = text.split("## Add FlowDec to your agent", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "README has no python example under 'Add FlowDec to your agent'"
    return match.group(1)


def test_readme_example_runs_and_cleans_frames():
    code = _example()
    assert len(code.strip().splitlines()) <= 16
    namespace: dict = {}
    with flowdec.plugins.use_plugin_manager():
        exec(compile(code, str(README), "exec"), namespace)
    assert namespace["action"]["action"] == 1  # "move forward 75 cm" -> first FORWARD step
    assert isinstance(namespace["obs"]["rgb"], np.ndarray)
    assert namespace["obs"]["rgb"].shape == (128, 128, 3)
