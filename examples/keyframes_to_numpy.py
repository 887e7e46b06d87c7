"""Read keyframes from an MCAP log into numpy arrays: ego poses, speeds, style-pool trajectories, an image.

Run: python examples/keyframes_to_numpy.py [LOG.mcap]   (without an argument it makes a small log first)
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from d3moe_logs.contract import Style
from d3moe_logs.features import decode_image
from d3moe_logs.reader import LogReader


def small_log() -> Path:
    from d3moe_converters.navsim import NavsimSource, convert_log
    from d3moe_logs.synth import SynthConfig, write_navsim_world

    out = Path(tempfile.mkdtemp(prefix="d3moe-example-"))
    rep = write_navsim_world(out, SynthConfig(logs=1, frames=16, seed=6, cameras=("CAM_F0",), image_size=(320, 180)))
    path = out / "log.mcap"
    convert_log(NavsimSource(out, "synth"), rep.log_names[0], path)
    return path


def main(path: Path) -> None:
    with LogReader(path) as log:
        kfs = list(log.iter_keyframes())
    poses = np.stack([k.ego.world_pose_se2 for k in kfs])  # (N, 3) x, y, heading in world
    speeds = np.array([k.ego.speed_mps for k in kfs])  # (N,)
    pools = np.stack([k.style_pool.poses() for k in kfs if k.style_pool is not None])  # (M, 3, 8, 3)
    image = decode_image(kfs[0].images["CAM_F0"], (90, 160))  # (H, W, 3) uint8 RGB
    print(f"{len(kfs)} keyframes; world poses {poses.shape}; speed {speeds.min():.1f}..{speeds.max():.1f} m/s")
    print(f"style pools {pools.shape}; mean 4 s progress per style:",
          {s.label: round(float(pools[:, int(s), -1, 0].mean()), 1) for s in Style})
    print("first image", image.shape, image.dtype)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else small_log())
