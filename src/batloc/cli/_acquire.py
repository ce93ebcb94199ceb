"""``batloc acquire --camera replay:DIR|sim|zivid --out VIEWS_DIR``: camera + turntable into a views folder."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("acquire")
    def acquire_cmd(
        camera: str = typer.Option(..., "--camera", help="replay:DIR (a views folder), sim (the digital twin) or "
                                   "zivid[:SERIAL] (needs the [zivid] extra; the operator turns the table)."),
        out: Path = typer.Option(..., "--out", help="Views folder to write: view_00.ply ... and views.json."),
        angles: Optional[str] = typer.Option(None, "--angles", help="Table angles in degrees, comma-separated "
                                             "(default: the source's own, or 8 evenly spaced)."),
        seed: int = typer.Option(0, "--seed", help="sim: the case's seed."),
        stride: int = typer.Option(4, "--stride", min=1, help="sim: camera pixel stride (1 = full resolution)."),
        zivid_settings: Optional[Path] = typer.Option(None, "--zivid-settings", help="zivid: a settings .yml "
                                                      "exported from Zivid Studio."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar or summary."),
    ):
        """Turn the table and capture at each angle, writing each view as it lands (views.json last)."""
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        from ..acquisition.devices import acquire_views, default_angles, open_devices
        from ..errors import InputError
        from ..io import write_cloud, write_json_atomic
        from ._common import console, stdout_console

        con = console(quiet)

        def ask(message: str) -> None:
            typer.prompt(message + " (press Enter)", default="", show_default=False, err=True)

        cam, table, have = open_devices(camera, seed=seed, stride=stride, zivid_settings=zivid_settings, ask=ask)
        if angles is not None:
            try:
                todo = [float(a) for a in angles.split(",") if a.strip()]
            except ValueError:
                raise InputError(None, f"--angles must be numbers separated by commas, not {angles!r}") from None
            if not todo:
                raise InputError(None, "--angles is empty")
        else:
            todo = have or default_angles(8)
        out.mkdir(parents=True, exist_ok=True)
        names, done = [], []
        try:
            with Progress(TextColumn("[bold]acquiring"), BarColumn(), MofNCompleteColumn(),
                          TextColumn("{task.fields[what]}"), TimeElapsedColumn(), console=con,
                          disable=quiet) as bar:
                task = bar.add_task("views", total=len(todo), what="")
                for i, (a, cloud) in enumerate(acquire_views(cam, table, todo)):
                    name = f"view_{i:02d}.ply"
                    write_cloud(out / name, cloud)
                    names.append(name)
                    done.append(a)
                    bar.update(task, advance=1, what=f"{a:g} deg: {len(cloud)} points")
        finally:
            cam.close()
            table.close()
        write_json_atomic(out / "views.json", {"angles_deg": done, "files": names})
        if not quiet:
            stdout_console().print(f"{len(done)} views -> {out}")
