"""``d3moe-logs demo``: the whole pipeline on the built-in synthetic world, offline, in a few minutes."""

from __future__ import annotations

import time
from pathlib import Path

import click

from d3moe_logs.cli._common import human_bytes, progress

# Held-out seed: the built-in checkpoint was trained on worlds from other seeds (model/README.md).
DEMO_SEED = 1_000


@click.command()
@click.option("-o", "--out", "out_dir", default="d3moe-demo", show_default=True, type=click.Path(file_okay=False))
@click.option("--logs", default=2, show_default=True, type=click.IntRange(1, 50))
@click.option("--frames", default=40, show_default=True, type=click.IntRange(12, 2000), help="2 Hz frames per log.")
@click.option("--seed", default=DEMO_SEED, show_default=True, type=int)
@click.option("--checkpoint", default="builtin", show_default=True)
@click.option("--no-view", is_flag=True, help="Skip writing the Rerun recording.")
def demo(out_dir: str, logs: int, frames: int, seed: int, checkpoint: str, no_view: bool) -> None:
    """Synthesize a world, convert it, replay it with the planner, print the eval table, write a Rerun file.

    \b
    Example:
      d3moe-logs demo -o d3moe-demo
      rerun d3moe-demo/view/*.rrd
    """
    from d3moe_converters.navsim import convert_navsim
    from d3moe_logs.contract import CAMERAS
    from d3moe_logs.evaluate import evaluate, format_report, load_replay
    from d3moe_logs.replay import ReplayOptions, replay_log
    from d3moe_logs.synth import SynthConfig, write_navsim_world
    from d3moe_model.builtin import resolve_checkpoint
    from d3moe_model.planner import TorchPlanner

    t_start = time.perf_counter()
    out = Path(out_dir)
    world, logs_dir, replay_dir, view_dir = out / "world", out / "logs", out / "replay", out / "view"
    ckpt = resolve_checkpoint(checkpoint)
    planner = TorchPlanner.from_checkpoint(ckpt)
    cams = tuple(c for c in CAMERAS if c in planner.cameras) or ("CAM_F0",)
    click.echo(f"1/5 synthesize {logs} logs x {frames} frames (seed {seed}, cameras {', '.join(cams)}) -> {world}")
    bar = progress(logs * frames, "synth")
    try:
        write_navsim_world(world, SynthConfig(logs=logs, frames=frames, seed=seed, cameras=cams, image_size=(640, 360)), progress=bar.update)
    finally:
        bar.close()
    click.echo(f"2/5 convert NAVSIM layout -> MCAP with style pools -> {logs_dir}")
    reports = convert_navsim(world, "synth", logs_dir, workers=1)
    for r in reports:
        if not r.ok:
            raise click.ClickException(f"conversion of {r.log_name} failed: {r.error}")
        click.echo(f"    {r.output}: {r.frames} keyframes, {r.style_pools} style pools, {human_bytes(r.bytes_out)}")
    click.echo(f"3/5 replay with the {'built-in' if checkpoint == 'builtin' else ''} checkpoint {ckpt} -> {replay_dir}")
    replays = []
    options = ReplayOptions()
    from d3moe_logs import __version__

    meta = {**planner.replay_metadata(), "tool_version": __version__, "device": "cpu"}
    for r in reports:
        assert r.output is not None
        src = Path(r.output)
        dst = replay_dir / f"{src.stem}.replay.mcap"
        rep = replay_log(src, dst, planner, options, replay_metadata=meta)
        replays.append(dst)
        click.echo(
            f"    {dst}: {rep.planned} keyframes planned, {1000 * rep.plan_seconds / max(rep.planned, 1):.1f} ms/keyframe "
            f"(3 styles, {options.steps} steps)"
        )
    click.echo("4/5 eval")
    kfs = [kf for p in replays for kf in load_replay(p)]
    click.echo(format_report(evaluate(kfs)))
    rrds: list[Path] = []
    if not no_view:
        click.echo(f"5/5 Rerun recordings -> {view_dir}")
        from d3moe_logs.view import build_recording

        for p in replays:
            rrd = view_dir / f"{p.stem}.rrd"
            build_recording(p, out_rrd=rrd)
            rrds.append(rrd)
    click.echo("")
    click.echo(f"done in {time.perf_counter() - t_start:.0f} s. Open the results:")
    if rrds:
        click.echo(f"  Rerun:      rerun {rrds[0]}")
    click.echo(f"  Foxglove:   open {replays[0]} (File > Open local file); the /d3moe/markers/* topics draw in a 3D panel")
    click.echo(f"  inspect:    d3moe-logs info {replays[0]}")
    click.echo(f"  tables:     d3moe-logs eval {replay_dir} --format markdown")
