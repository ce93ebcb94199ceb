"""Fault campaigns on Dask (issue 16): cases drawn from (seed, index), records streamed one a line,
a campaign killed and resumed (nothing lost, nothing repeated), a worker killed mid-case retried.

The campaigns (marked slow) are tiny (3-4 cases, ``small`` camera stride, preset A) and use campaign seeds whose
first cases are all of one module type with the CAD in its canonical frame, so the workers share
one cached reference.
"""
from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from batloc.campaign import (
    BAD_KINDS,
    MODULE_TYPES,
    TOL_MM,
    VERDICTS,
    draw_case,
    read_records,
    run_campaign,
    run_case,
    tally,
    verdict,
)
from batloc.errors import InputError

SEED = 3967    # cases 0-4: prismatic6_w140, canonical CAD, good inputs
SEED_KILL = 4029  # cases 0-4: the same module type, canonical CAD
FAST = {"preset": "A", "small": True}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("reference-cache")


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


# --------------------------------------------------------------------------- (a) the draw, the verdict
def test_draw_case_is_a_function_of_seed_and_index():
    a, b = draw_case(11, 7), draw_case(11, 7)
    assert a == b and a.seed == 11 and a.index == 7
    assert draw_case(11, 8) != a and draw_case(12, 7) != a
    code = "from batloc.campaign import draw_case; print(repr(draw_case(11, 7)))"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == repr(a), p.stderr  # the same case in another process
    with pytest.raises(InputError):
        draw_case(-1, 0)


def test_the_distribution_covers_what_it_declares():
    specs = [draw_case(5, i) for i in range(600)]
    bad = [s.bad_input for s in specs]
    assert 0.15 < np.mean([b != "none" for b in bad]) < 0.25
    assert set(bad) == {"none", *BAD_KINDS}
    assert {s.module_type for s in specs} == set(range(len(MODULE_TYPES)))
    assert {s.fixture for s in specs} == {"posts", "none", "base_block", "jaws", "pallet_jaws"}
    assert {s.orientation for s in specs} == {"vertical", "horizontal"} and {s.export_frame for s in specs} == {
        "canonical", "random"}
    assert {len(s.dropped_views) for s in specs} == {0, 1, 2}
    assert all(0.1 <= s.depth_noise_mm <= 0.3 and 0.01 <= s.flying_pixel_fraction <= 0.05 for s in specs)
    assert all((s.wrong_module_type is not None) == (s.bad_input == "wrong_module") for s in specs)
    assert all(s.wrong_module_type != s.module_type for s in specs)
    assert draw_case(5, 0, bad_fraction=0.0).bad_input == "none"


def test_the_cylindrical_family_replaces_some_modules_and_leaves_every_other_draw_as_it_was():
    import dataclasses

    cyl = len(MODULE_TYPES) - 1
    old = [draw_case(7373, i, cylindrical_fraction=0.0, design_fraction=0.0) for i in range(400)]
    new = [draw_case(7373, i, design_fraction=0.0) for i in range(400)]
    assert all(s.module_type != cyl for s in old)
    # the record of held-out campaign 7373 (drawn before the family existed) is reproduced with 0
    assert (old[1].module_type, old[1].sim_seed, old[29].fixture) == (2, 29166097, "pallet_jaws")
    hit = [n.module_type == cyl for n in new]
    assert 0.10 < np.mean(hit) < 0.20
    for o, n, h in zip(old, new, hit):
        assert dataclasses.replace(n, module_type=o.module_type) == o  # nothing else moves
        assert h or n == o
    assert all(n.wrong_module_type != n.module_type for n in new)


def test_drawn_designs_replace_some_modules_and_leave_every_other_draw_as_it_was():
    """A share of the modules are designs drawn for the case (odd cell counts among them, which no
    plant module type has); 0 draws the campaigns recorded before them."""
    import dataclasses

    old = [draw_case(5353, i, design_fraction=0.0) for i in range(300)]
    new = [draw_case(5353, i) for i in range(300)]
    assert all(s.design is None for s in old)
    hit = [n.design is not None for n in new]
    assert 0.22 < np.mean(hit) < 0.38
    for o, n in zip(old, new):
        assert dataclasses.replace(n, design=None) == o  # nothing else moves
    drawn = [n for n in new if n.design is not None]
    cells = {n.module_spec().n_cells for n in drawn}
    assert any(c % 2 for c in cells) and any(c % 2 == 0 for c in cells)
    assert {n.kind for n in drawn} == {"pouch", "prismatic"}
    d = drawn[0].describe()
    assert d["module"] == f"drawn_{d['kind']}{drawn[0].module_spec().n_cells}" and d["design"] == drawn[0].design
    assert drawn[0].module_spec() == drawn[0].module_spec()  # the same design wherever it is drawn


def test_verdicts():
    ok, err = [True, True, False], [0.5, 1.9, 7.0]  # the 7 mm point is withheld: not milled
    assert verdict("none", "ok", [True, True, True], [0.5, 1.9, 0.1]) == "correct"
    assert verdict("none", "partial", ok, err) == "partial"
    assert verdict("none", "partial", [True, True, True], err) == "silently_wrong"
    assert verdict("none", "rejected", [False] * 3, err) == "rejected"
    assert verdict("none", "input_error", [], []) == "rejected"
    assert verdict("wrong_module", "ok", [True], [np.inf]) == "silently_wrong"
    assert verdict("partial_scan", "partial", ok, err) == "wrong_input_accepted"
    assert verdict("wrong_calibration", "rejected", ok, err) == "wrong_input_rejected"
    assert verdict("none", "ok", [True], [np.nan]) == "silently_wrong"  # no truth is never "within tolerance"
    t = tally([{"index": 0, "verdict": "correct"}, {"index": 1, "verdict": "error"}, {"index": 0, "verdict": "x"}])
    assert list(t) == list(VERDICTS) and t["correct"] == 1 and t["error"] == 1 and sum(t.values()) == 2


def test_read_records_drops_a_truncated_last_line(tmp_path):
    p = tmp_path / "c.jsonl"
    good = '{"seed": 1, "index": 0, "verdict": "correct"}\n{"seed": 1, "index": 1, "verdict": "partial"}\n'
    p.write_text(good + '{"seed": 1, "ind')
    assert [r["index"] for r in read_records(p)] == [0, 1] and p.read_text() != good
    assert [r["index"] for r in read_records(p, repair=True)] == [0, 1] and p.read_text() == good
    p.write_text('{"seed": 1, "index": 0}\nnot json\n{"seed": 1, "index": 2}\n')
    with pytest.raises(InputError, match="line 2"):
        read_records(p)
    assert read_records(tmp_path / "none.jsonl") == []


# --------------------------------------------------------------------------- (b) a tiny campaign
@pytest.mark.slow  # a Dask cluster and real (small) cases: 7-25 s
def test_tiny_campaign_streams_one_record_a_case(tmp_path, cache):
    out = tmp_path / "c.jsonl"
    seen = []

    def on_result(*a):
        seen.append(a)
        if a[2] == 1:  # after the first record the file is replaced (a new inode), as `git stash` does
            copy = out.with_suffix(".copy")
            copy.write_bytes(out.read_bytes())
            os.replace(copy, out)

    s = run_campaign(3, SEED, out, workers=2, cache_dir=cache, on_result=on_result, **FAST)
    recs = _lines(out)  # every record in the file that is there now
    assert sorted(r["index"] for r in recs) == [0, 1, 2] and s.n_run == 3 and s.n_resumed == 0
    assert [a[2] for a in seen] == [0, 1, 2, 3] and seen[0][0] is None and seen[-1][1] == s.tally
    assert sum(s.tally.values()) == 3 and s.tally["error"] == 0
    for r in recs:
        assert r["seed"] == SEED and r["verdict"] in VERDICTS and r["verdict"] != "error", r
        assert r["variant"] == f"{r['kind']}_{r['orientation']}_{r['fixture']}_{r['export_frame']}"
        assert r["status"] in ("ok", "partial", "rejected", "input_error") and r["bad_input"] == "none"
        n = r["n_points"]
        assert n > 20 and len(r["errors_mm"]) == len(r["point_ok"]) == len(r["sigma_mm"]) == n
        err = np.array(r["errors_mm"], float)
        assert np.all(np.isfinite(err)) and np.median(err) < 10.0  # mm, robot frame, against the twin's truth
        ok = np.array(r["point_ok"])
        assert r["n_ok"] == ok.sum()
        if r["verdict"] in ("correct", "partial") and ok.any():
            assert r["max_ok_error_mm"] == pytest.approx(err[ok].max(), abs=1e-3) and err[ok].max() <= TOL_MM
        assert r["timings_s"]["total"] >= r["timings_s"]["localize"] > 0
        assert r["decided_on_deformed"] is None or isinstance(r["decided_on_deformed"], str)
    here = run_case(draw_case(SEED, 2), cache_dir=cache, **FAST)  # case 2 again, in this process
    there = next(r for r in recs if r["index"] == 2)
    assert here["status"] == there["status"] and here["point_ok"] == there["point_ok"]
    np.testing.assert_allclose(here["errors_mm"], there["errors_mm"], atol=0.01)
    before = out.read_bytes()
    again = run_campaign(3, SEED, out, workers=2, cache_dir=cache, **FAST)  # all there: nothing runs
    assert again.n_run == 0 and again.n_resumed == 3 and out.read_bytes() == before and again.tally == s.tally
    with pytest.raises(InputError, match="seed"):  # another campaign's file is never mixed in
        run_campaign(3, SEED + 1, out, workers=2, cache_dir=cache, **FAST)
    with pytest.raises(InputError, match="placement found"):  # nor one that finds the placement
        run_campaign(3, SEED, out, workers=2, cache_dir=cache, up_given=False, **FAST)


def test_a_file_drawn_before_the_cylindrical_family_is_not_resumed_with_it(tmp_path):
    # case 3 of SEED is a cylindrical module in today's draw and a prismatic one in a campaign recorded
    # before the family existed: resuming that file with today's draw would mix the two
    old = draw_case(SEED, 3, cylindrical_fraction=0.0)
    assert draw_case(SEED, 3).module_type == len(MODULE_TYPES) - 1 != old.module_type
    rec = {"schema": "batloc.campaign/1", **old.describe(), "preset": "A", "small": True, "up_given": True,
           "status": "ok", "verdict": "correct"}
    out = tmp_path / "old.jsonl"
    out.write_text(json.dumps(rec) + "\n")
    with pytest.raises(InputError, match="cylindrical-fraction 0"):
        run_campaign(4, SEED, out, workers=1, **FAST)
    assert out.read_text() == json.dumps(rec) + "\n"  # left as it was


def test_a_case_without_its_up_direction_finds_the_placement(cache):
    """--find-up: the case is localized as `localize` without --reference-up does; the record says so."""
    spec = draw_case(SEED, 2)
    rec = run_case(spec, cache_dir=cache, up_given=False, **FAST)
    assert rec["up_given"] is False and rec["verdict"] in VERDICTS and rec["verdict"] != "silently_wrong", rec
    assert rec["decided_on_deformed"] == "chosen"  # its rivals were decided on the deformed models: the record says so


# --------------------------------------------------------------------------- (c) kill and resume
@pytest.mark.slow  # a Dask cluster and real (small) cases: 7-25 s
def test_killed_campaign_resumes_without_loss_or_repeat(tmp_path, cache):
    out = tmp_path / "c.jsonl"
    n = 4
    cmd = [sys.executable, "-m", "batloc", "campaign", "--cases", str(n), "--seed", str(SEED_KILL), "--out", str(out),
           "--workers", "2", "--preset", "A", "--small", "--cache-dir", str(cache), "--quiet"]
    p = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while not (out.exists() and out.read_bytes().count(b"\n") >= 1):
        assert p.poll() is None, p.stderr.read().decode()
        assert time.monotonic() - t0 < 240, "no record within 240 s"
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)  # the campaign and its cluster (scheduler, nannies, workers)
    p.wait(timeout=30)
    p.stderr.close()
    first = out.read_bytes()
    n_first = first.count(b"\n")
    assert 1 <= n_first < n, "the campaign finished before it could be killed"
    with open(out, "ab") as fh:  # a record cut off mid-write
        fh.write(b'{"schema":"batloc.campaign/1","seed":4029,"index":3,"sim_se')
    seen = []
    s = run_campaign(n, SEED_KILL, out, workers=2, cache_dir=cache, on_result=lambda *a: seen.append(a), **FAST)
    final = out.read_bytes()
    recs = _lines(out)
    assert final.startswith(first), "the records already there were changed"
    assert sorted(r["index"] for r in recs) == list(range(n)), "a case was lost or repeated"
    assert s.n_resumed == n_first and s.n_run == n - n_first and len(seen) == 1 + n - n_first
    assert seen[0][2] == n_first and all(r["verdict"] != "error" for r in recs)
    done_first = {json.loads(line)["index"] for line in first.splitlines()}
    assert {a[0]["index"] for a in seen[1:]}.isdisjoint(done_first)  # nothing already done ran again


# --------------------------------------------------------------------------- (d) a worker dies
def _flaky_case(spec, *, marker: str, raises: int, dies: int, **kw):
    """Index ``raises`` always raises; index ``dies`` kills its own worker process the first time."""
    if spec.index == raises:
        raise ValueError("a case that cannot run")
    if spec.index == dies and not os.path.exists(marker):
        with open(marker, "w") as fh:
            fh.write(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return run_case(spec, **kw)


@pytest.mark.slow  # a Dask cluster and real (small) cases: 7-25 s
def test_worker_killed_mid_case_is_retried_and_a_raising_case_is_an_error_record(tmp_path, cache):
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers need not import this file
    marker = tmp_path / "died"
    fn = functools.partial(_flaky_case, marker=str(marker), raises=0, dies=1)
    s = run_campaign(3, SEED, tmp_path / "c.jsonl", workers=2, cache_dir=cache, case_fn=fn, **FAST)
    recs = {r["index"]: r for r in _lines(tmp_path / "c.jsonl")}
    assert sorted(recs) == [0, 1, 2] and s.tally["error"] == 1
    assert recs[0]["verdict"] == "error" and "ValueError: a case that cannot run" in recs[0]["error"]
    assert recs[0]["variant"] == draw_case(SEED, 0).variant  # an error record still says which case it was
    dead_pid = marker.read_text()
    assert recs[1]["verdict"] != "error" and recs[1]["worker"].split(":")[1] != dead_pid  # rerun on a live worker
    assert recs[2]["verdict"] != "error"


# --------------------------------------------------------------------------- (e) the command line
def _cli(capsys, *argv):
    from batloc.cli import main

    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, [line for line in err.splitlines() if line.strip()]


@pytest.mark.parametrize("argv, words", [
    (["--cases", "3", "--out", "c.jsonl"], "Missing option '--seed'"),
    (["--seed", "1", "--out", "c.jsonl"], "Missing option '--cases'"),
    (["--cases", "0", "--seed", "1", "--out", "c.jsonl"], "--cases"),
    (["--cases", "many", "--seed", "1", "--out", "c.jsonl"], "--cases"),
    (["--cases", "2", "--seed", "1", "--out", "c.jsonl", "--workers", "2", "--scheduler", "tcp://h:8786"],
     "not both"),
    (["--cases", "2", "--seed", "1", "--out", "c.jsonl", "--preset", "Q"], "unknown preset"),
    (["--cases", "2", "--seed", "1", "--out", "c.jsonl", "--frobnicate"], "No such option"),
])
def test_cli_bad_arguments_one_line_exit_2(capsys, tmp_path, monkeypatch, argv, words):
    monkeypatch.chdir(tmp_path)
    code, _, err = _cli(capsys, "campaign", *argv)
    assert code == 2 and len(err) == 1 and err[0].startswith("batloc: error:") and words in err[0], err
    assert not (tmp_path / "c.jsonl").exists()


def test_cli_without_dask_names_the_extra(capsys, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # as if not installed
    code, _, err = _cli(capsys, "campaign", "--cases", "2", "--seed", "1", "--out", str(tmp_path / "c.jsonl"))
    assert code == 2 and len(err) == 1 and "pip install 'batloc[campaign]'" in err[0], err


def test_cli_help_and_another_campaigns_file(capsys, tmp_path):
    code, out, _ = _cli(capsys, "campaign", "--help")
    assert code == 0 and "--scheduler" in out and "--workers" in out and "resumes" in out
    f = tmp_path / "c.jsonl"
    f.write_text(json.dumps({"seed": 9, "index": 0, "preset": "B", "verdict": "correct"}) + "\n")
    code, _, err = _cli(capsys, "campaign", "--cases", "2", "--seed", "1", "--out", str(f))
    assert code == 2 and len(err) == 1 and "seed 9" in err[0], err
