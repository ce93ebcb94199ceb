"""``batloc campaign``: a fault campaign of twin cases on Dask (local cluster or a scheduler), resumable."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._common import OneLineUsage

#: The running tally the progress bar shows (the other verdicts are in the final line).
SHOWN = (("correct", "green"), ("partial", "cyan"), ("rejected", "yellow"), ("silently_wrong", "bold red"))


def _quiet_dask(record) -> bool:
    """Drop Dask's (``distributed.*``) log records below ERROR."""
    return record.levelno >= 40 or not record.name.startswith(("distributed", "tornado", "bokeh"))


def register(app: typer.Typer) -> None:
    @app.command("campaign", cls=OneLineUsage)
    def campaign(
        cases: int = typer.Option(..., "--cases", min=1, help="Number of cases (indices 0 .. N-1)."),
        seed: int = typer.Option(..., "--seed", min=0, help="The campaign's seed: with a case's index it "
                                 "determines the case (held out from tuning unless you tuned on it)."),
        out: Path = typer.Option(..., "--out", help="JSON-lines output, one case a line; rerunning with the "
                                 "same file resumes (only the missing cases run)."),
        workers: Optional[int] = typer.Option(None, "--workers", min=1, help="Worker processes of a local Dask "
                                              "cluster (default: this machine's cores)."),
        scheduler: Optional[str] = typer.Option(None, "--scheduler", metavar="ADDR", help="A running Dask "
                                                "scheduler, tcp://HOST:PORT, instead of a local cluster."),
        preset: str = typer.Option("B", "--preset", help="Pipeline preset: A, B or C."),
        bad_fraction: float = typer.Option(0.2, "--bad-fraction", min=0.0, max=1.0,
                                           help="Share of cases with a deliberately wrong input."),
        cylindrical_fraction: float = typer.Option(0.15, "--cylindrical-fraction", min=0.0, max=1.0,
                                                   help="Share of cases with the cylindrical-cell module (0 "
                                                   "draws the campaigns recorded before it existed)."),
        design_fraction: float = typer.Option(0.3, "--design-fraction", min=0.0, max=1.0,
                                              help="Share of cases with a module design drawn for the case (any "
                                              "cell count, sizes +-5 %) instead of a plant module type (0 draws "
                                              "the campaigns recorded before designs were)."),
        cache_dir: Optional[Path] = typer.Option(None, "--cache-dir", help="Reference cache the workers share "
                                                 "(default $BATLOC_CACHE or ~/.cache/batloc)."),
        small: bool = typer.Option(False, "--small", help="Coarse camera stride: a quick smoke run, not evidence."),
        find_up: bool = typer.Option(False, "--find-up", help="Do not give the cases' up direction: the pipeline "
                                     "finds how each module stands (as `localize` without --reference-up)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress on stderr."),
    ):
        """Run N twin cases (variants, deformation, noise, flying pixels, missing views, fixtures, wrong
        inputs) through the pipeline on Dask and score each against truth (docs/campaign.md)."""
        import importlib.util

        from ..errors import InputError
        from ._common import console, progress_line

        if workers is not None and scheduler is not None:
            raise InputError(None, "give --workers (a local cluster) or --scheduler, not both")
        if importlib.util.find_spec("distributed") is None:
            raise InputError(None, "`batloc campaign` needs Dask distributed: pip install 'batloc[campaign]'")
        import logging

        from ..campaign import run_campaign, summary_line

        if not logging.getLogger().isEnabledFor(logging.DEBUG):  # Dask's own chatter only under -v
            for h in logging.getLogger().handlers:
                h.addFilter(_quiet_dask)
        con = console(quiet)
        if con.is_terminal and not quiet:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            bar = Progress(TextColumn("campaign"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                           TextColumn("{task.description}"), console=con, transient=False)
            task = bar.add_task("", total=cases)

            def on_result(rec, counts, done, total):
                text = "  ".join(f"[{style}]{name.replace('_', ' ')} {counts.get(name, 0)}[/]"
                                 for name, style in SHOWN)
                bar.update(task, completed=done, description=text)
        else:
            bar = None

            def on_result(rec, counts, done, total):
                if rec is None:
                    if done:
                        progress_line(con, f"resuming {out}: {done} of {total} cases already there")
                    return
                progress_line(con, f"case {rec['index']} {rec['variant']} ({rec['bad_input']}) -> {rec['verdict']} "
                                   f"[{done}/{total}: {summary_line(counts)}]")

        if bar is not None:
            bar.start()
        try:
            s = run_campaign(cases, seed, out, workers=workers, scheduler=scheduler, preset=preset,
                             on_result=on_result, small=small, cache_dir=cache_dir, bad_fraction=bad_fraction,
                             up_given=not find_up, cylindrical_fraction=cylindrical_fraction,
                             design_fraction=design_fraction)
        finally:
            if bar is not None:
                bar.stop()
        typer.echo(f"wrote {out}: {s.n_cases} cases ({s.n_resumed} resumed, {s.n_run} run now) in "
                   f"{s.wall_s / 60:.1f} min: {summary_line(s.tally)}")
