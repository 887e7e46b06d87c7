"""`d3moe-logs train` end to end: in process, and as a 2-process torchrun (gloo on CPU) on a synthetic log."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from d3moe_converters.navsim import NavsimSource, convert_log
from d3moe_logs.cli.main import cli
from d3moe_logs.synth import SynthConfig, write_navsim_world


@pytest.fixture(scope="module")
def small_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("trainworld")
    rep = write_navsim_world(root, SynthConfig(logs=1, frames=20, seed=21, cameras=("CAM_F0",), image_size=(256, 144)))
    out = root / "log.mcap"
    assert convert_log(NavsimSource(root, "synth"), rep.log_names[0], out).ok
    return out


def test_train_cli_writes_checkpoints_that_replay(small_log: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(cli, ["train", str(small_log), "-o", str(tmp_path / "run"), "--epochs", "1", "--batch-size", "4", "--val", "0"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "training keyframes" in res.output and (tmp_path / "run" / "last" / "model.safetensors").is_file()
    res = runner.invoke(cli, ["replay", str(small_log), "--checkpoint", str(tmp_path / "run" / "last"), "-o", str(tmp_path / "r.mcap")], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "keyframes planned" in res.output


def test_train_cli_bad_checkpoint_is_one_line(small_log: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["replay", str(small_log), "--checkpoint", str(tmp_path / "nope"), "-o", str(tmp_path / "x.mcap")])
    assert res.exit_code != 0 and "no such checkpoint folder" in res.output and "Traceback" not in res.output


def test_torchrun_two_processes(small_log: Path, tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port", "29517",
           "-m", "d3moe_logs.cli.main", "train", str(small_log), "-o", str(tmp_path / "ddp"), "--epochs", "1", "--batch-size", "4", "--val", "0"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "ddp" / "last" / "checkpoint.json").is_file()
