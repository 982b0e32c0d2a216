"""``columba demo [MISSION] [--out DIR]``: daemon, simulated vehicles and agents on loopback."""

from __future__ import annotations

from pathlib import Path

import click

from columba.gcs.errors import invalid_input_exits_2


@click.command(name="demo")
@click.argument("mission", required=False)
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("columba-demo"),
              show_default=True, help="Where figures, .tlog files, logs and result.json go.")
@click.option("--timeout", type=float, default=300.0, show_default=True, help="Give up after this many seconds of flight.")
@click.option("--no-figures", is_flag=True, help="Skip the figures (faster).")
@click.option("--web", is_flag=True,
              help="Serve the live web view during the demo (http://127.0.0.1:8080 if free) and save a screenshot "
                   "of it mid-flight among the figures (needs a headless Chromium).")
@invalid_input_exits_2
def command(mission: str | None, out_dir: Path, timeout: float, no_figures: bool, web: bool) -> None:
    """Fly MISSION (default: the paper's Table 2 scenario) end to end on 127.0.0.1.

    Starts `columba gcs serve`, `columba sim spawn` and `columba agent run` as separate
    processes on free ports, uploads and starts the mission, follows it to the end,
    prints the result table and writes figures and .tlog files into --out.  Exit status
    0 only if the mission completed with no conflict (< 2 r_p) and no tube exit.
    With --web the daemon's live view is up during the flight; its address and operator
    token are printed.
    """
    import sys

    from columba.gcs.demo import DemoSettings, resolve_mission, run_demo

    path = resolve_mission(mission)
    status = run_demo(DemoSettings(mission=path, out_dir=out_dir, timeout_s=timeout, figures=not no_figures, web=web),
                      echo=lambda line: click.echo(line))
    sys.exit(status)
