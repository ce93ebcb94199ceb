"""``batloc bcpd``: BCPD / BCPD++ on two point files, with the reference program's parameters."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

#: the reference program's default for ``-f``, the same as ``BCPDConfig.kdtree_sigma``'s (repeated
#: here so that the option list does not import the registration code; a test keeps them equal)
REFERENCE_KDTREE_SIGMA = 0.20


def _read_points(path: Path):
    from ..errors import InputError
    from ..io import MIN_EXTENT_MM, read_cloud, read_matrix_txt

    suffix = path.suffix.lower()
    if suffix == ".txt":
        pts = read_matrix_txt(path, min_cols=1)
    elif suffix in (".ply", ".pcd", ".xyz"):
        pts = read_cloud(path).points
    else:
        raise InputError(path, f"unsupported point file {suffix!r}; use .txt (one point a row) or .ply")
    import numpy as np

    extent = float(np.max(np.ptp(pts, axis=0))) if len(pts) > 1 else 0.0
    if len(pts) < 2 or extent == 0.0:
        raise InputError(path, "needs at least two distinct points")
    if extent < MIN_EXTENT_MM:
        raise InputError(path, f"extent is only {extent:.4g} across: this looks like metres; "
                         "batloc needs millimetres (scale the file by 1000)")
    return pts


def _write_points(path: Path, pts) -> None:
    import numpy as np

    from ..errors import InputError
    from ..io import atomic_path, write_cloud

    suffix = path.suffix.lower()
    if suffix == ".txt":
        with atomic_path(path) as tmp:
            np.savetxt(tmp, pts, fmt="%.10g", delimiter="\t")
    elif suffix in (".ply", ".pcd", ".xyz"):
        if pts.shape[1] != 3:
            raise InputError(path, f"{suffix} needs 3D points; these have {pts.shape[1]} columns (use .txt)")
        write_cloud(path, pts)
    else:
        raise InputError(path, f"unsupported output {suffix!r}; use .txt or .ply")


def register(app: typer.Typer) -> None:
    @app.command("bcpd")
    def bcpd_command(
        target: Path = typer.Option(..., "--target", "-x", help="Target X (fixed): .txt or .ply."),
        source: Path = typer.Option(..., "--source", "-y", help="Source Y (deformed): .txt or .ply."),
        out: Path = typer.Option(..., "--out", "-o", help="Deformed source, row for row (.txt or .ply)."),
        omega: float = typer.Option(0.0, "--omega", "-w", help="Outlier probability."),
        lmbd: float = typer.Option(2.0, "--lambda", "-l", help="Deformation rigidity lambda."),
        beta: float = typer.Option(2.0, "--beta", "-b", help="Kernel width (normalised units)."),
        gamma: float = typer.Option(1.0, "--gamma", "-g", help="Scale of the initial sigma."),
        kappa: float = typer.Option(1e20, "--kappa", "-k", help="Mixing-coefficient randomness."),
        tol: float = typer.Option(1e-4, "--tol", "-c", help="Convergence tolerance on sigma."),
        max_iter: int = typer.Option(500, "--max-iter", "-n", help="Maximum loops."),
        min_iter: int = typer.Option(30, "--min-iter", "-N", help="Minimum loops."),
        kernel: str = typer.Option("gauss", "--kernel", "-G", help="gauss | imq | rq."),
        normalize: str = typer.Option("e", "--normalize", "-u", help="e | x | y | n."),
        nystrom_g: Optional[int] = typer.Option(None, "--nystrom-g", "-K", help="Nystrom samples for G."),
        nystrom_p: Optional[int] = typer.Option(None, "--nystrom-p", "-J", help="Nystrom samples for P."),
        kdtree: bool = typer.Option(False, "--kdtree", "-p", help="KD-tree E-step once sigma is small."),
        kdtree_sigma: float = typer.Option(
            REFERENCE_KDTREE_SIGMA, "--kdtree-sigma", "-f",
            help="With --kdtree: sigma (normalised) below which the KD-tree takes over."),
        downsample: Optional[str] = typer.Option(None, "--downsample", "-D",
                                                 help="BCPD++: 'B,5000,0.02' (X|Y|B, count, voxel)."),
        seed: int = typer.Option(0, "--seed", "-r", help="Random seed."),
        query: Optional[Path] = typer.Option(None, "--query", help="Extra source-frame points to carry along."),
        query_out: Optional[Path] = typer.Option(None, "--query-out",
                                                 help="Deformed query points + per-point std (.txt)."),
    ):
        """Non-rigid registration (BCPD / BCPD++): writes the deformed source, row for row."""
        import numpy as np
        from pydantic import ValidationError

        from ..errors import InputError
        from ..registration.bcpd import BCPDConfig, bcpd

        try:
            cfg = BCPDConfig(omega=omega, lmbd=lmbd, beta=beta, gamma=gamma, kappa=kappa, tol=tol,
                             max_iter=max_iter, min_iter=min_iter, kernel=kernel, normalize=normalize,
                             nystrom_g=nystrom_g, nystrom_p=nystrom_p, kdtree=kdtree,
                             kdtree_sigma=kdtree_sigma,
                             downsample=downsample, seed=seed)
        except ValidationError as e:
            err = e.errors()[0]
            raise InputError(None, f"bad option {'.'.join(map(str, err['loc']))}: {err['msg']}") from None
        if (query is None) != (query_out is None):
            raise InputError(query or query_out, "--query and --query-out go together")
        X = _read_points(target)
        Y = _read_points(source)
        if X.shape[1] != Y.shape[1]:
            raise InputError(source, f"has {Y.shape[1]} columns but the target {target} has {X.shape[1]}")
        Q = None
        if query is not None:
            Q = _read_points(query)
            if Q.shape[1] != X.shape[1]:
                raise InputError(query, f"has {Q.shape[1]} columns, expected {X.shape[1]}")
        res = bcpd(X, Y, cfg, query=Q)
        _write_points(out, res.y)
        if query_out is not None:
            _write_points(query_out, np.column_stack([res.query_y, res.query_std]))
        typer.echo(f"bcpd: {res.n_iter} loops, sigma {res.sigma_normalized:.4g} (normalised), "
                   f"s {res.s:.6g}, {res.timings['total']:.2f} s -> {out}", err=True)
