"""Throughput of ``d3moe-logs convert rosbag`` beside ``rosbags-convert`` (ROS1 -> ROS2 mcap), same bag, same run.

The bag is the synthetic world written as ROS1 (``d3moe-logs synth rosbag``), image-heavy: by default 8
cameras at 1920x1080 JPEG over 300 keyframes (2 Hz), with 10 Hz odometry and tf and 2 Hz detections. Both
tools run as separate processes (start-up included), alternately, ``--repeat`` times; the best time of
each is reported as MB/s of source bag, then one more untimed round samples each run's peak memory (the
PSS of all its processes together, every 20 ms; Linux). ``rosbags-convert`` re-frames every message
(ROS1 -> CDR) into a ROS2 mcap bag; ``d3moe-logs`` copies every message unchanged *and* writes the /d3moe
keyframes (ego state, agents, images, calibration, tf, markers, style pool).

    python benchmarks/convert_rosbag.py                      # 8 cameras, 300 frames (~200 MB bag)
    python benchmarks/convert_rosbag.py --cameras CAM_F0     # 1 camera (~35 MB bag)
    python benchmarks/convert_rosbag.py --frames 60 --repeat 1 --image-size 640x360   # quick

The bag is cached under ``--cache`` (default ``$TMPDIR/d3moe_bench_rosbag``), keyed by its options. Our
packages' bytecode is compiled first, as ``pip install`` compiles rosbags': an editable install run with
``PYTHONDONTWRITEBYTECODE`` would otherwise compile our modules again at every start (~0.06 s).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def make_bag(cache: Path, *, frames: int, cameras: str, size: str) -> Path:
    bag = cache / f"synth_{frames}f_{cameras.replace(',', '-')}_{size}.bag"
    if bag.exists():
        return bag
    cache.mkdir(parents=True, exist_ok=True)
    print(f"writing {bag} (once) ...", flush=True)
    subprocess.run(
        [sys.executable, "-m", "d3moe_logs.cli.main", "synth", "rosbag", "-o", str(bag), "--frames", str(frames),
         "--cameras", cameras, "--image-size", size],
        check=True,
    )
    return bag


def compile_our_packages() -> None:
    import compileall

    import d3moe_converters
    import d3moe_logs

    for pkg in (d3moe_logs, d3moe_converters):
        compileall.compile_dir(str(Path(pkg.__file__).parent), quiet=1)


def timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    res = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    dt = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{res.stderr}")
    return dt


def _tree_pss_kb(pgid: int) -> int:
    """Proportional set size (shared pages split between the processes sharing them, so forked processes
    are not counted twice) of every process in the process group, in kB (Linux /proc)."""
    total = 0
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            if int(stat.rsplit(")", 1)[1].split()[2]) != pgid:
                continue
            for line in Path(f"/proc/{d}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1])
        except (OSError, ValueError, IndexError):
            continue  # ended meanwhile
    return total


def peak_memory_mb(cmd: list[str]) -> float:
    """The most memory the command's processes held together (sum of PSS, sampled every 20 ms); an untimed
    run of its own, since the sampling costs CPU."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    peak = 0
    while proc.poll() is None:
        peak = max(peak, _tree_pss_kb(proc.pid))
        time.sleep(0.02)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed")
    return peak / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--cameras", default="all")
    ap.add_argument("--image-size", default="1920x1080")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "d3moe_bench_rosbag")
    args = ap.parse_args()
    if shutil.which("rosbags-convert") is None:
        raise SystemExit("rosbags-convert not found (pip install rosbags)")
    bag = make_bag(args.cache, frames=args.frames, cameras=args.cameras, size=args.image_size)
    compile_our_packages()
    mb = bag.stat().st_size / 1e6
    work = Path(tempfile.mkdtemp(prefix="bench_rosbag_"))
    ours = [sys.executable, "-m", "d3moe_logs.cli.main", "convert", "rosbag", str(bag)]
    runs: dict[str, list[str]] = {
        "rosbags-convert (ROS1 -> ROS2 mcap)": ["rosbags-convert", "--src", str(bag), "--dst-storage", "mcap", "--dst"],
        "d3moe-logs convert rosbag": [*ours, "-o"],
        "d3moe-logs convert rosbag --compression lz4": [*ours, "--compression", "lz4", "-o"],
        # rosbags-convert writes its mcap chunks uncompressed: this row compares like with like
        "d3moe-logs convert rosbag --compression none": [*ours, "--compression", "none", "-o"],
        "d3moe-logs convert rosbag --compression none --no-style-pool": [*ours, "--compression", "none", "--no-style-pool", "-o"],
        "d3moe-logs convert rosbag --no-style-pool": [*ours, "--no-style-pool", "-o"],
    }
    best: dict[str, float] = {k: float("inf") for k in runs}
    memory: dict[str, float] = {}
    try:
        for i in range(args.repeat + 1):  # the last round measures memory, untimed
            for name, cmd in runs.items():
                out = work / f"out{i}_{abs(hash(name))}" if name.startswith("rosbags") else work / f"out{i}_{abs(hash(name))}.mcap"
                if i < args.repeat:
                    best[name] = min(best[name], timed([*cmd, str(out)]))
                else:
                    memory[name] = peak_memory_mb([*cmd, str(out)])
                if out.is_dir():
                    shutil.rmtree(out)
                else:
                    out.unlink(missing_ok=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    base = best[next(iter(runs))]
    print(f"bag: {bag.name}  {mb:.1f} MB, {args.frames} frames, cameras {args.cameras} at {args.image_size}")
    print(f"best of {args.repeat} (whole process, start-up included); peak memory: PSS of all its processes together")
    for name, dt in best.items():
        print(f"  {name:<62} {dt:7.2f} s  {mb / dt:7.1f} MB/s  x{base / dt:.2f} vs rosbags-convert  {memory[name]:5.0f} MB")


if __name__ == "__main__":
    main()
