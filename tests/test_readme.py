"""The README's first two commands are the demo and the tests; CI runs the latter verbatim."""

import re
from pathlib import Path

from click.testing import CliRunner

from latentshield.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```(?:bash|sh|console)\n(.*?)```", text, flags=re.S)
    return [line.strip() for b in blocks for line in b.splitlines()
            if line.strip() and not line.strip().startswith("#")]


def test_first_two_commands_are_demo_then_tests():
    cmds = _readme_commands()
    assert "latentshield demo" in cmds[0]
    assert "pytest" in cmds[1] and "pip install" in cmds[1]


def test_ci_runs_the_readme_test_command_verbatim():
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.lstrip().startswith("#")]
    assert _readme_commands()[1] in ci


def test_every_cli_command_in_the_readme_exists():
    runner = CliRunner()
    for cmd in _readme_commands():
        for sub in re.findall(r"latentshield ([a-z][a-z-]*)", cmd):
            result = runner.invoke(main, [sub, "--help"])
            assert result.exit_code == 0, f"README mentions `latentshield {sub}`: {result.output}"
