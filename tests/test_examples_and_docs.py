"""Every example runs offline in seconds; every CLI command is documented in the README and has help text."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from d3moe_logs.cli.main import COMMANDS, cli

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
# train_builtin.py takes 45 minutes at full size; here it runs as a smoke test on a tiny world.
ARGS = {"train_builtin.py": ["--logs", "2", "--frames", "20", "--epochs", "1", "--batch-size", "8", "--no-install"]}


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(example: Path, tmp_path: Path) -> None:
    text = example.read_text()
    assert text.lstrip().startswith('"""'), f"{example.name} must start with a docstring saying what it shows"
    args = list(ARGS.get(example.name, []))
    if example.name == "train_builtin.py":
        args += ["--work", str(tmp_path)]
    proc = subprocess.run([sys.executable, str(example), *args], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip(), f"{example.name} printed nothing"


def test_every_command_is_in_the_readme_with_help() -> None:
    readme = (ROOT / "README.md").read_text()
    runner = CliRunner()
    for name in COMMANDS:
        assert re.search(rf"`{name}( |`)", readme), f"README does not document {name}"
        res = runner.invoke(cli, [name, "--help"], catch_exceptions=False)
        assert res.exit_code == 0, name
        assert "Example" in res.output or "Commands:" in res.output, name  # groups list their subcommands
        sub = re.findall(r"^  (\w+)\s", res.output.split("Commands:")[1], flags=re.M) if "Commands:" in res.output else []
        for s in sub:
            sres = runner.invoke(cli, [name, s, "--help"], catch_exceptions=False)
            assert sres.exit_code == 0 and "Example" in sres.output, f"{name} {s}"
            assert f"{name} {s}" in readme, f"README does not document {name} {s}"
    assert "d3moe-logs demo" in readme and "python -m pytest -q" in readme
