"""``d3moe-logs eval``: the paper's tables from replay outputs."""

from __future__ import annotations

import click

from d3moe_logs.cli._common import expand_logs


@click.command("eval")
@click.argument("replays", nargs=-1, required=True, type=click.Path())
@click.option("--format", "fmt", type=click.Choice(["table", "markdown", "json"]), default="table", show_default=True)
@click.option("--by-log", is_flag=True, help="One set of tables per log, then the total.")
@click.option("--no-baseline", is_flag=True, help="Skip scoring the constant-velocity baseline.")
def eval_cmd(replays: tuple[str, ...], fmt: str, by_log: bool, no_baseline: bool) -> None:
    """Scores per style and for the selection, Best-of-Three, attribution, kinematics, routing.

    \b
    Example:
      d3moe-logs eval replays/ --format markdown
    """
    import json

    from d3moe_logs.evaluate import evaluate, format_report, load_replay

    paths = expand_logs(replays)
    per_log = {str(p): load_replay(p, score_baseline=not no_baseline) for p in paths}
    everything = [kf for kfs in per_log.values() for kf in kfs]
    if fmt == "json":
        doc = {"total": evaluate(everything)}
        if by_log:
            doc["by_log"] = {p: evaluate(k) for p, k in per_log.items() if k}
        click.echo(json.dumps(doc, indent=2))
        return
    md = fmt == "markdown"
    if by_log:
        for p, kfs in per_log.items():
            if kfs:
                click.echo(("## " if md else "== ") + p)
                click.echo(format_report(evaluate(kfs), markdown=md))
                click.echo("")
        click.echo(("## " if md else "== ") + "all logs")
    click.echo(format_report(evaluate(everything), markdown=md))
