"""Convert a NAVSIM/OpenScene log programmatically: synthesize a tiny world, convert one log, read it back.

Run: python examples/convert_navsim_log.py [OUT_DIR]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from d3moe_converters.navsim import NavsimSource, convert_log
from d3moe_logs.reader import LogReader
from d3moe_logs.synth import SynthConfig, write_navsim_world


def main(out_dir: Path) -> None:
    world = out_dir / "world"
    rep = write_navsim_world(world, SynthConfig(logs=1, frames=16, seed=5, cameras=("CAM_F0",), image_size=(320, 180)))
    log_name = rep.log_names[0]
    report = convert_log(NavsimSource(world, "synth"), log_name, out_dir / f"{log_name}.mcap", maps_dir=world / "maps")
    print(f"{report.output}: {report.frames} keyframes, {report.images} images, {report.style_pools} style pools")
    with LogReader(out_dir / f"{log_name}.mcap") as log:
        first = next(iter(log.iter_keyframes()))
        print("first keyframe:", first.token, "ego at", first.ego.position_m, "cameras", list(first.images))


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="d3moe-example-")))
