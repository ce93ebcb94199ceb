"""bench/fault_campaign.py's report: the per-family table, the refused correct fits and the gate
values come from the records as they are (synthetic records, no campaign run)."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _report_module(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    spec = importlib.util.spec_from_file_location("fault_campaign", BENCH / "fault_campaign.py")
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "fault_campaign", mod)
    spec.loader.exec_module(mod)
    return mod


def _rec(index, kind, orientation, verdict, errors, ok, tripped=(), contact=0, irregularity=1.0, n_views=8):
    return {"index": index, "seed": 1, "kind": kind, "orientation": orientation, "variant": f"{kind}_{orientation}_x_y",
            "bad_input": "none", "verdict": verdict, "status": "rejected" if verdict == "rejected" else "ok",
            "errors_mm": errors, "point_ok": ok, "point_ids": [f"p{i}" for i in range(len(errors))],
            "point_status": ["ok" if o else "uncertain" for o in ok], "n_points": len(errors), "n_ok": sum(ok),
            "n_views": n_views, "tripped": list(tripped), "reasons": ["r"], "depth_noise_mm": 0.1,
            "quality": {"contact_regions": contact}, "gate_values": {"max_stack_irregularity_mm": irregularity}}


def test_report_tables_follow_the_records(monkeypatch):
    fc = _report_module(monkeypatch)
    recs = [
        _rec(0, "pouch", "vertical", "correct", [0.2, 0.4, 0.6, 0.8], [True] * 4, irregularity=1.5),
        _rec(1, "pouch", "vertical", "partial", [0.3, 1.9], [True, False], contact=2, irregularity=3.0),
        _rec(2, "pouch", "vertical", "rejected", [0.5, 0.7], [False, False], tripped=["flip_margin"]),
        _rec(3, "prismatic", "horizontal", "rejected", [9.0, 0.7], [False, False],
             tripped=["coverage", "rigid_inliers"]),
    ]
    fam = {row[0]: row for row in fc._families([r for r in recs])}
    assert fam["pouch vertical"][1:5] == [3, "66.7%", "62.5%", "62.5%"]  # 5 of 8 points ok
    assert fam["pouch vertical"][5:] == ["0.40", "0.76", "0.80"]  # over the 5 ok points
    assert fam["prismatic horizontal"][2] == "0.0%" and fam["prismatic horizontal"][5] == "-"
    text = fc._refused_correct_fits(recs)
    assert text.startswith("1 of the 2 rejected") and "| flip_margin | 1 |" in text
    recs[2]["tripped"] = ["flip_margin", "max_sigma_mm"]  # a point check does not make it two gates
    assert "| flip_margin | 1 |" in fc._refused_correct_fits(recs)
    recs[2]["tripped"] = ["flip_margin"]
    cases = fc._rejected_cases(recs)
    # 2: its ok points (none) within tolerance -> a loss; 3: coverage alone (rigid_inliers is a module gate too)
    assert cases.startswith("Had the module gates let them through, 0 of the 2")
    assert "| 2 | pouch_vertical_x_y | 8 | no | flip_margin | 0 | - | loss |" in cases
    recs[3]["point_status"] = ["ok", "uncertain"]
    recs[3]["tripped"] = ["coverage", "max_sigma_mm"]  # a point check does not count as a module gate
    cases = fc._rejected_cases(recs)
    assert "1 of the 2" in cases and "| 3 | prismatic_horizontal_x_y | 8 | no | coverage | 1 | 9.00 | save |" in cases
    assert "| coverage | save | 1 |" in cases and "| flip_margin | loss | 1 |" in cases
    gv = {row[0]: row for row in fc._gate_values(recs)}
    # only correctly fitted cases count, split by contact; the limits are the gate defaults
    assert gv["max_stack_irregularity_mm (no contact)"][1:4] == [2, "1.25", "1.5"]
    assert gv["max_stack_irregularity_mm (with contact)"][1:] == [1, "3", "3", 4.0]
    a = SimpleNamespace(cases=4, preset="B", seed=1, find_up=True, bad_fraction=0.2, cylindrical_fraction=0.15,
                        design_fraction=0.3, out=fc.DEFAULT_OUT, workers=2, scheduler=None)
    s = SimpleNamespace(n_run=4, n_resumed=0, wall_s=60.0, tally={})
    md = fc.report(recs, a, s, "- header\n")
    assert "## Good inputs by module family and orientation" in md and "| pouch vertical | 3 |" in md


def test_the_module_table_splits_drawn_designs_by_cell_count_parity(monkeypatch):
    fc = _report_module(monkeypatch)
    recs = [
        {**_rec(0, "pouch", "vertical", "correct", [0.2, 0.4], [True, True]), "module": "pouch12"},
        {**_rec(1, "prismatic", "vertical", "rejected", [0.5, 0.7], [False, False], tripped=["flip_margin"]),
         "module": "drawn_prismatic11"},
        {**_rec(2, "prismatic", "vertical", "silently_wrong", [9.0], [True]), "module": "drawn_prismatic9",
         "bad_input": "wrong_calibration"},
        {**_rec(3, "pouch", "vertical", "partial", [0.3, 1.0], [True, False]), "module": "drawn_pouch10"},
    ]
    assert fc._module_group(recs[1]) == "drawn prismatic, odd cell count"
    rows = {r[0]: r for r in fc._modules(recs)}
    assert rows["pouch12"][1:6] == [1, 1, "100.0%", 0, 0]
    # two odd designs: one good input rejected as ambiguous, one wrong input accepted silently wrong
    assert rows["drawn prismatic, odd cell count"][1:6] == [2, 1, "0.0%", 1, 1]
    assert rows["drawn pouch, even cell count"][1:4] == [1, 1, "100.0%"] and rows["drawn pouch, even cell count"][6:] \
        == ["0.30", "0.30", "0.30"]


def test_the_conditions_table_separates_symmetric_designs_and_undeclared_contact(monkeypatch):
    fc = _report_module(monkeypatch)
    recs = [
        {**_rec(0, "pouch", "vertical", "correct", [0.2, 0.4], [True, True]), "module": "pouch12", "fixture": "posts"},
        {**_rec(1, "pouch", "vertical", "rejected", [3.0], [False], tripped=["max_stack_strain"]),
         "module": "pouch12", "fixture": "jaws", "fixture_given": False},
        {**_rec(2, "pouch", "vertical", "partial", [0.6, 5.0], [True, False]), "module": "pouch12",
         "fixture": "jaws", "fixture_given": True},
        {**_rec(3, "prismatic", "vertical", "rejected", [0.5], [False], tripped=["flip_margin"]),
         "module": "drawn_prismatic11", "fixture": "none"},
        {**_rec(4, "prismatic", "horizontal", "rejected", [0.5], [False], tripped=["flip_margin", "coverage"]),
         "module": "prismatic8", "fixture": "base_block", "fixture_given": False},
    ]
    rows = {tuple(r[:3]): r[3:] for r in fc._conditions(recs)}
    even = "plant type or even-count design"
    assert rows[(even, "vertical", "clear")] == [1, 0, "0.0%", 0, 0, "0.30", "0.40"]
    assert rows[(even, "vertical", "touching, undeclared")] == [1, 1, "100.0%", 0, 0, "-", "-"]
    # a partial case's ok errors count, its withheld point does not
    assert rows[(even, "vertical", "touching, declared")] == [1, 0, "0.0%", 0, 1, "0.60", "0.60"]
    assert rows[("odd-count design", "vertical", "clear")][:4] == [1, 1, "100.0%", 1]
    assert rows[(even, "horizontal", "touching, undeclared")][:4] == [1, 1, "100.0%", 1]
