"""Train a tiny D3-MoE planner for one short epoch on a freshly synthesized log, then load it back.

Run: python examples/train_tiny_planner.py
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from d3moe_converters.navsim import NavsimSource, convert_log
from d3moe_logs.dataset import KeyframeIndex, McapKeyframeSource
from d3moe_logs.synth import SynthConfig, write_navsim_world
from d3moe_model.config import get_preset
from d3moe_model.planner import TorchPlanner
from d3moe_model.train import train


def main() -> None:
    out = Path(tempfile.mkdtemp(prefix="d3moe-example-"))
    rep = write_navsim_world(out / "world", SynthConfig(logs=1, frames=24, seed=11, cameras=("CAM_F0",), image_size=(512, 288)))
    log = out / "log.mcap"
    convert_log(NavsimSource(out / "world", "synth"), rep.log_names[0], log)
    config = get_preset("tiny", image_hw=(64, 128))  # as the built-in checkpoint: quick on a CPU
    index = KeyframeIndex.build([log], cameras=config.cameras)
    source = McapKeyframeSource(index, cameras=config.cameras, image_hw=config.image_hw)
    report = train(source, None, preset=config, out_dir=out / "run", epochs=1, batch_size=8, lr=1e-3)
    print(f"trained on {report.n_train} keyframes; {report.parameters:,} parameters; checkpoint {report.last_dir}")
    planner = TorchPlanner.from_checkpoint(report.last_dir)
    print("planner cameras", planner.cameras, "image", planner.image_hw)


if __name__ == "__main__":
    main()
