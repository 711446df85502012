"""README.md holds the two set-up commands and the current scene reference."""
import os
import re

from pdem.scene import schema_markdown
from conftest import ROOT


def test_readme_scene_reference_is_generated_from_the_schema():
    text = open(os.path.join(ROOT, "README.md")).read()
    assert schema_markdown() in text


def test_ci_runs_exactly_the_readme_test_command():
    text = open(os.path.join(ROOT, "README.md")).read()
    blocks = re.findall(r"```bash\n(.*?)\n```", text, re.S)
    test_command = next(b for b in blocks if "pytest" in b)
    ci = open(os.path.join(ROOT, ".ci", "run")).read()
    assert test_command.strip() in ci.splitlines()
