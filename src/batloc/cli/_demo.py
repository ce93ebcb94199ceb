"""``batloc demo``: simulate a deformed module and run the whole pipeline on it."""
from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo_cmd(
        out: Path = typer.Option(Path("out/demo"), "--out", help="Folder for the case, result and report."),
        seed: int = typer.Option(3, "--seed", help="Seed of the simulated case."),
        kind: str = typer.Option("pouch", "--kind", help="pouch or prismatic."),
        preset: str = typer.Option("B", "--preset", help="Preset to run."),
        quiet: bool = typer.Option(False, "--quiet", "-q"),
    ):
        """Simulate a module, localize its support points with preset B, compare with the truth."""
        from ._runner import run_demo

        raise typer.Exit(run_demo(out=out, seed=seed, kind=kind, preset=preset, quiet=quiet))
