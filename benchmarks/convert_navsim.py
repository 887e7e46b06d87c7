"""Throughput and memory of the NAVSIM converter beside a plain mcap copy of the same JPEG bytes, same run.

The log is the synthetic world in the NAVSIM layout (``d3moe_logs.synth.write_navsim_world``): by default
one log of 200 keyframes with all 8 cameras at 1920x1080, with its GeoJSON map. Three conversions, each in a
fresh process, alternately, ``--repeat`` times (best time of each kept):

- ``ours``: ``convert_log(NavsimSource(root, split), log, out, maps_dir=ROOT/maps, style_pool=False)``;
- ``ours + style pool``: the same with ``style_pool=True`` (the paper's offline style augmentation), the pools
  computed by one worker process per CPU (at most 8) while the log is written, as ``d3moe-logs convert`` does;
- ``plain mcap copy``: the same JPEG files read from disk and written with ``mcap.writer.Writer`` -- one
  channel per camera, 4 MiB zstd chunks like ours (at the library's level 3; ours are level 1, and ours are
  stored uncompressed where zstd would save less than 5 %), nothing else.

The synthetic images are clean renders by default: small JPEGs (~85-105 KB) that zstd still halves. Real
nuPlan camera JPEGs are ~125-285 KB and barely compress; ``--image-noise 2.5`` adds sensor noise that makes
the synthetic ones like them (~220 KB, ~2 % to zstd). The header line says which.

Times are taken inside each process around the conversion (interpreter start-up left out); MB/s are of
image bytes. The peak RSS is the process's ``VmHWM`` (high-water mark of resident memory). Prints one table
with the figures and their targets.

    python benchmarks/convert_navsim.py                    # 200 frames (~140 MB of JPEGs), under 3 minutes
    python benchmarks/convert_navsim.py --frames 1000      # the full target (~700 MB; synthesis ~4 min once)
    python benchmarks/convert_navsim.py --frames 40 --image-size 640x360 --repeat 1   # quick
    python benchmarks/convert_navsim.py --image-noise 2.5   # JPEGs of real nuPlan size (~350 MB)

The synthetic world is cached under ``--cache`` (default ``$TMPDIR/d3moe_bench_navsim``), keyed by its
options; outputs go to a temporary folder that is removed afterwards.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPLIT = "synth"
LOG = "synth-0-0"
CHUNK_SIZE = 4 * 1024 * 1024  # d3moe_logs.writer.LogWriter's default
MODES = ("ours", "ours + style pool", "plain mcap copy")


def make_world(cache: Path, *, frames: int, size: tuple[int, int], noise: float) -> Path:
    """The synthetic NAVSIM world (one log, 8 cameras), generated once per option set."""
    from d3moe_logs.contract import CAMERAS
    from d3moe_logs.synth import SynthConfig, write_navsim_world

    root = cache / (f"navsim_{frames}f_{size[0]}x{size[1]}" + (f"_noise{noise:g}" if noise else ""))
    done = root / ".complete"
    if done.exists():
        return root
    shutil.rmtree(root, ignore_errors=True)
    print(f"writing the synthetic log to {root} (once) ...", flush=True)
    t0 = time.perf_counter()
    config = SynthConfig(logs=1, frames=frames, split=SPLIT, cameras=tuple(CAMERAS), image_size=size, image_noise=noise)
    write_navsim_world(root, config)
    done.write_text("")
    print(f"  {time.perf_counter() - t0:.0f} s", flush=True)
    return root


def peak_rss_mb() -> float:
    """This process's peak resident memory in MB (``VmHWM``; ``ru_maxrss`` where /proc is missing)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e6
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6


def cpu_seconds() -> float:
    """CPU time of this process and its ended children (the style pool workers), user + system."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def plain_copy(root: Path, out: Path) -> int:
    """Every camera JPEG of the log, as raw bytes, one mcap channel per camera; returns the image bytes."""
    from mcap.writer import CompressionType, Writer

    from d3moe_converters.navsim.source import NavsimSource

    source = NavsimSource(root, SPLIT)
    frames = source.load_frames(LOG)
    image_bytes = 0
    with out.open("wb") as stream:
        writer = Writer(stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        writer.start(profile="", library="plain-copy")
        schema = writer.register_schema("jpeg", "", b"")
        channels: dict[str, int] = {}
        for frame in frames:
            t = int(frame["timestamp"]) * 1000
            for cam, info in (frame.get("cams") or {}).items():
                data = source.read_blob(str(info.get("data_path", "")))
                if data is None:
                    continue
                if cam not in channels:
                    channels[cam] = writer.register_channel(f"/{cam}/image", "jpeg", schema)
                writer.add_message(channels[cam], log_time=t, data=data, publish_time=t)
                image_bytes += len(data)
        writer.finish()
    return image_bytes


def jpeg_savings(root: Path, sample: int = 64) -> float:
    """How much zstd level 1 shrinks the log's JPEGs (a sample of them): real camera JPEGs, ~2 %."""
    import zstandard

    every = sorted((root / "sensor_blobs").rglob("*.jpg"))
    files = every[:: max(1, len(every) // sample)]
    raw = packed = 0
    for f in files:
        data = f.read_bytes()
        raw += len(data)
        packed += len(zstandard.compress(data, 1))
    return 1.0 - packed / max(raw, 1)


def child(mode: str, root: Path, out: Path) -> None:
    """One conversion in this (fresh) process; prints a JSON line with its time, bytes and peak RSS."""
    from d3moe_converters.navsim import convert_log
    from d3moe_converters.navsim.source import NavsimSource
    from d3moe_logs.style_workers import default_workers

    source = NavsimSource(root, SPLIT)
    cpu0 = cpu_seconds()
    t0 = time.perf_counter()
    if mode == "plain mcap copy":
        image_bytes = plain_copy(root, out)
        pools = 0
    else:
        report = convert_log(
            source, LOG, out, maps_dir=source.maps_dir, style_pool=mode != "ours", pool_workers=default_workers()
        )
        if not report.ok:
            raise SystemExit(f"conversion failed: {report.error}")
        image_bytes, pools = report.image_bytes, report.style_pools
    seconds = time.perf_counter() - t0
    record = {
        "seconds": seconds,
        "image_bytes": image_bytes,
        "style_pools": pools,
        "peak_rss_mb": peak_rss_mb(),
        # the largest style pool worker process (they have ended by now)
        "worker_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024 / 1e6,
        "cpu_seconds": cpu_seconds() - cpu0,
    }
    print(json.dumps(record))


def run_child(mode: str, root: Path, out: Path) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--child", mode, "--root", str(root), "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"{mode} failed:\n{res.stderr}")
    out.unlink(missing_ok=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--image-size", default="1920x1080", help="WIDTHxHEIGHT")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument(
        "--image-noise",
        type=float,
        default=0.0,
        help="sensor noise of the synthetic images (grey levels); 2.5: JPEGs the size of real nuPlan ones",
    )
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "d3moe_bench_navsim")
    ap.add_argument("--child", choices=MODES, help=argparse.SUPPRESS)
    ap.add_argument("--root", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.root, args.out)
        return
    width, height = (int(v) for v in args.image_size.lower().split("x"))
    root = make_world(args.cache, frames=args.frames, size=(width, height), noise=args.image_noise)
    work = Path(tempfile.mkdtemp(prefix="bench_navsim_"))
    best: dict[str, dict[str, float]] = {}
    peak = 0.0
    try:
        for i in range(args.repeat):
            for mode in MODES:
                r = run_child(mode, root, work / f"out{i}.mcap")
                if mode != "plain mcap copy":
                    peak = max(peak, r["peak_rss_mb"])
                if mode not in best or r["seconds"] < best[mode]["seconds"]:
                    best[mode] = r
    finally:
        shutil.rmtree(work, ignore_errors=True)

    mb = best["ours"]["image_bytes"] / 1e6
    rate = {m: best[m]["image_bytes"] / 1e6 / best[m]["seconds"] for m in MODES}
    ratio = rate["ours"] / rate["plain mcap copy"]
    ratio_pool = rate["ours + style pool"] / rate["plain mcap copy"]
    extra = best["ours + style pool"]["seconds"] / best["ours"]["seconds"] - 1.0
    pools = int(best["ours + style pool"]["style_pools"])
    per_pool_ms = (best["ours + style pool"]["seconds"] - best["ours"]["seconds"]) / max(pools, 1) * 1e3
    pool_cpu_ms = (best["ours + style pool"]["cpu_seconds"] - best["ours"]["cpu_seconds"]) / max(pools, 1) * 1e3
    ours_cpu_ms = best["ours"]["cpu_seconds"] / args.frames * 1e3
    ours_ms = best["ours"]["seconds"] / args.frames * 1e3
    print(
        f"\n{args.frames} frames x 8 cameras at {width}x{height}, image noise {args.image_noise:g}: {mb:.0f} MB of "
        f"JPEGs ({mb / (8 * args.frames) * 1e3:.0f} KB each, zstd -1 shrinks them by {jpeg_savings(root):.0%}), "
        f"{pools} style pools; best of {args.repeat}, each run a fresh process"
    )
    rows = [
        ("ours, MB/s of images", f"{rate['ours']:.1f}", "", None),
        ("ours + style pool, MB/s", f"{rate['ours + style pool']:.1f}", "", None),
        ("plain mcap copy, MB/s", f"{rate['plain mcap copy']:.1f}", "", None),
        ("ours / plain", f"{ratio:.2f}", ">= 0.80", ratio >= 0.8),
        ("ours + style pool / plain", f"{ratio_pool:.2f}", "", None),
        ("style pool adds", f"{extra:+.0%} ({per_pool_ms:.0f} ms/pool)", "< 20 %", extra < 0.2),
        ("style pool CPU per keyframe", f"{pool_cpu_ms:.1f} ms", "", None),
        ("conversion per keyframe (wall / CPU)", f"{ours_ms:.1f} / {ours_cpu_ms:.1f} ms", "", None),
        ("peak RSS of the converter", f"{peak:.0f} MB", "< 500 MB (1,000 frames)", peak < 500.0),
        ("peak RSS of a style pool worker", f"{best['ours + style pool']['worker_peak_rss_mb']:.0f} MB", "", None),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"  {'':{w0}}  {'measured':>{w1}}  target")
    for name, value, target, ok in rows:
        mark = "" if ok is None else ("  ok" if ok else "  MISSED")
        print(f"  {name:{w0}}  {value:>{w1}}  {target}{mark}")
    for mode in MODES:
        print(f"  ({mode}: {best[mode]['seconds']:.2f} s, peak RSS {best[mode]['peak_rss_mb']:.0f} MB)")


if __name__ == "__main__":
    main()
