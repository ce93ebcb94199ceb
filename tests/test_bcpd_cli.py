"""``batloc bcpd``: reference parameter names, .txt/.ply in and out, exit codes."""
from __future__ import annotations

import numpy as np

from batloc.cli import main


def test_cli_fish2d_txt_matches_reference(shared_data, tmp_path):
    d = shared_data / "bcpd_reference" / "fish2d"
    out = tmp_path / "y.txt"
    rc = main(["bcpd", "-x", str(d / "fish-x.txt"), "-y", str(d / "fish-y.txt"), "-w0.0", "-b2.0",
               "-l2.0", "-g3.0", "-c1e-6", "-n500", "--out", str(out)])
    assert rc == 0
    y = np.loadtxt(out)
    ref = np.loadtxt(d / "y_demoA.txt")
    assert y.shape == ref.shape
    assert np.abs(y - ref).max() < 1e-4


def test_cli_long_names_ply_and_query(tmp_path, rng):
    from batloc.io import read_cloud, write_cloud

    p = rng.normal(size=(300, 3))
    Y = p / np.linalg.norm(p, axis=1, keepdims=True) * [40.0, 25.0, 15.0]
    X = Y + [1.0, 2.0, 0.5]
    write_cloud(tmp_path / "x.ply", X)
    write_cloud(tmp_path / "y.ply", Y)
    np.savetxt(tmp_path / "q.txt", Y[:5])
    rc = main(["bcpd", "--target", str(tmp_path / "x.ply"), "--source", str(tmp_path / "y.ply"),
               "--omega", "0.01", "--lambda", "50", "--beta", "2", "--gamma", "3", "--kappa", "1e20",
               "--tol", "1e-5", "--max-iter", "200", "--min-iter", "10", "--kernel", "gauss",
               "--normalize", "x", "--nystrom-g", "60", "--nystrom-p", "100", "--kdtree",
               "--downsample", "B,200,0.05", "--seed", "4", "--query", str(tmp_path / "q.txt"),
               "--query-out", str(tmp_path / "qo.txt"), "--out", str(tmp_path / "out.ply")])
    assert rc == 0
    y = read_cloud(tmp_path / "out.ply").points
    assert y.shape == (300, 3)
    assert np.median(np.linalg.norm(y - X, axis=1)) < 0.5
    qo = np.loadtxt(tmp_path / "qo.txt")
    assert qo.shape == (5, 4) and np.all(qo[:, 3] >= 0)


def test_cli_bad_input_exit_2_and_no_output(tmp_path, shared_data, capsys):
    d = shared_data / "bcpd_reference" / "fish2d"
    out = tmp_path / "y.txt"
    assert main(["bcpd", "-x", str(d / "fish-x.txt"), "-y", str(tmp_path / "missing.txt"),
                 "--out", str(out)]) == 2
    assert main(["bcpd", "-x", str(d / "fish-x.txt"), "-y", str(d / "fish-y.txt"), "-D", "Q,5",
                 "--out", str(out)]) == 2
    assert main(["bcpd", "-x", str(d / "fish-x.txt"), "-y", str(d / "fish-y.txt"), "--kernel", "nope",
                 "--out", str(out)]) == 2
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n4 5\n")
    assert main(["bcpd", "-x", str(bad), "-y", str(d / "fish-y.txt"), "--out", str(out)]) == 2
    assert not out.exists()
    err = capsys.readouterr().err
    assert "missing.txt" in err and "Traceback" not in err


def test_cli_kdtree_sigma_flag_reaches_the_config(shared_data, tmp_path, monkeypatch):
    """``-f`` / ``--kdtree-sigma``: the reference's default 0.20 when absent, the value when given."""
    import batloc.registration.bcpd as mod

    seen = []
    real = mod.bcpd

    def spy(X, Y, cfg, **kw):
        seen.append(cfg.kdtree_sigma)
        return real(X, Y, cfg, **kw)

    monkeypatch.setattr(mod, "bcpd", spy)
    d = shared_data / "bcpd_reference" / "fish2d"
    base = ["bcpd", "-x", str(d / "fish-x.txt"), "-y", str(d / "fish-y.txt"), "-p", "-g3.0",
            "--out", str(tmp_path / "y.txt")]
    assert main(base) == 0
    assert main(base + ["-f0.3"]) == 0
    assert main(base + ["--kdtree-sigma", "0.05"]) == 0
    assert seen == [0.20, 0.3, 0.05]
    from batloc.cli._bcpd import REFERENCE_KDTREE_SIGMA

    assert REFERENCE_KDTREE_SIGMA == mod.BCPDConfig().kdtree_sigma == 0.20
    assert main(base + ["-f", "0"]) == 2  # must be > 0
    assert len(seen) == 3
