"""``columba paper --out DIR``: the paper's Tables 1 and 3 and Figures 6-15 reproduced
offline, with one Markdown report comparing its numbers with ours (:mod:`columba.gcs.paper`).

Exit status: 0 written; 2 invalid input (``--out`` not writable, ``--seeds`` not a
positive integer: one line naming the option).
"""

from __future__ import annotations

from pathlib import Path

import click

from columba.gcs.errors import invalid_input_exits_2
from columba.planner.mission.schema import MissionError


@click.command(name="paper")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("columba-paper"),
              show_default=True, help="Where report.md, paper.json and figures/ go.")
@click.option("--seeds", "seeds", default="5", show_default=True, metavar="N",
              help="Table 3: planner seeds per planner.")
@click.option("--quick", is_flag=True, help="One Table 3 seed and only the figures the paper shows (the test's version).")
@invalid_input_exits_2
def command(out_dir: Path, seeds: str, quick: bool) -> None:
    """Reproduce the paper's tables and figures into --out, with report.md."""
    from columba.gcs.paper import PaperSettings, build_paper

    try:
        n = int(seeds, 10)
    except ValueError:
        n = 0
    if n < 1:
        raise MissionError(f"must be a positive integer, got {seeds!r}", source="columba paper", field="--seeds")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / ".columba-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise MissionError(f"cannot write there: {err.strerror or err}", source="columba paper",
                           field="--out") from None
    data = build_paper(PaperSettings(out_dir=out_dir, seeds=n, quick=quick))
    agree = sum(1 for c in data["claims"] if c["agrees"])
    click.echo(f"columba paper: {out_dir / 'report.md'} ({len(data['figures'])} figures; "
               f"{agree} of {len(data['claims'])} of the paper's claims agree, the others explained)")
