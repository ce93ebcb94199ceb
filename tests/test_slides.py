"""Slides along the stack: a swollen stack fits rigidly against either of its ends, so the
coarse stage's rivals include the chosen pose (or a rival) slid along the stack axis. They are
the same answer once the deformation is fitted; these tests check how they are found and how
the deformed check treats them (synthetic poses and fits, no pipeline run)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from batloc.registration.coarse import CoarseConfig, CoarseResult, Rival
from batloc.registration.decide import _same_answers, decide_on_deformed
from batloc.transforms import make_transform, rot_z


def _shift(d):
    return make_transform(np.eye(3), d)


class _Coarse(SimpleNamespace):
    slide_rivals = CoarseResult.slide_rivals
    decided_on_deformed = CoarseResult.decided_on_deformed
    deformed_check_rivals = CoarseResult.deformed_check_rivals


def test_slide_rivals_are_the_chosen_pose_moved_along_the_stack_within_the_cells_tolerance():
    # reference: stack along its z axis, 200 mm long; chosen pose: turned 90 deg about z, moved
    T = make_transform(rot_z(90.0)[:3, :3], [10.0, -5.0, 300.0])
    axis_cam = T[:3, :3] @ [0.0, 0.0, 1.0]
    rivals = (
        Rival(_shift(18.0 * axis_cam) @ T, 1, "slid", 0.01),                     # a slide: 18 mm < 15 % of 200
        Rival(_shift(40.0 * axis_cam) @ T, 1, "too far", 0.02),                   # 40 mm > 30 mm
        Rival(_shift([0.0, 0.0, 0.0]) @ T @ rot_z(180.0), 1, "turned", 0.02),
        Rival(_shift(18.0 * axis_cam) @ T, 0, "other face", 0.02),                # another resting orientation
        Rival(_shift(18.0 * axis_cam + 5.0 * np.cross(axis_cam, [1.0, 0, 0])) @ T, 1, "across", 0.03),
        Rival(_shift(-10.0 * axis_cam) @ T, 1, "clear", 0.5),                     # not close: no check needed
    )
    coarse = _Coarse(reference_to_camera=T, placement=1, rivals=rivals)
    cfg = CoarseConfig()
    found = coarse.slide_rivals(cfg, [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], 200.0)
    assert [r.name for r in found] == ["slid"]
    assert coarse.slide_rivals(cfg.model_copy(update={"slide_check": False}), [0, 0, 1.0], [0, 0, 0], 200.0) == []
    # a turn of more than slide_max_turn_deg is not a slide
    tilted = Rival(T @ rot_z(5.0), 1, "tilted", 0.01)
    coarse = _Coarse(reference_to_camera=T, placement=1, rivals=(tilted,))
    assert coarse.slide_rivals(cfg, [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], 200.0) == []


def _cand(name, answer):
    answer = np.asarray(answer, float)
    fit = SimpleNamespace(fine=SimpleNamespace(deformation=SimpleNamespace(transform=lambda P, a=answer: a)))
    return (name, SimpleNamespace(points_cam=np.zeros_like(answer)), fit)


def test_rivals_with_one_answer_share_their_decisions():
    pts = np.random.default_rng(0).normal(size=(20, 3)) * 50
    cands = [_cand("chosen", pts), _cand("a", pts + 200.0), _cand("a slid", pts + 200.0 + 1.0),
             _cand("b", pts - 150.0)]
    n = len(cands)
    lead = np.full((n, n), np.inf)
    beats = np.eye(n, dtype=bool)
    beats[0, 1], lead[0, 1], lead[1, 0] = True, 0.8, -0.8     # the chosen pose beats a ...
    beats[0, 3], lead[0, 3], lead[3, 0] = True, 0.6, -0.6     # ... and b
    lead[0, 2], lead[2, 0] = 0.04, -0.04                      # not "a slid": too close on its telling points
    _same_answers(cands, lead, beats, CoarseConfig())
    assert beats[0].all() and lead[0, 2] == pytest.approx(0.8)
    assert beats[1, 2] and beats[2, 1] and lead[1, 2] == np.inf
    assert not beats[1, 3] and not beats[3, 1]  # different answers are left as they were
    # answers farther apart than same_answer_mm stay apart
    cands[2] = _cand("a slid", pts + 200.0 + 4.0)
    beats2 = np.eye(n, dtype=bool)
    beats2[0, 1] = beats2[0, 3] = True
    _same_answers(cands, np.full((n, n), np.inf), beats2, CoarseConfig())
    assert not beats2[0, 2]


def test_an_agreed_slide_neither_caps_the_margin_nor_counts_as_the_rival():
    slid = Rival(_shift([0.0, 0.0, 18.0]), 1, "slid", 0.011)
    clear = Rival(_shift([0.0, 0.0, -200.0]) @ rot_z(180.0), 1, "turned", 0.4)
    coarse = _Coarse(reference_to_camera=np.eye(4), placement=1, rivals=(slid, clear), flip_margin=0.011)
    cfg = SimpleNamespace(coarse=CoarseConfig(deformed_check_below=0.15, deformed_min_turn_deg=90.0))
    pose, fit = SimpleNamespace(placement=1), object()
    args = (pose, fit, coarse, None, None, None, None, None, None, cfg)
    margin, p, f, won = decide_on_deformed(*args)
    assert margin == pytest.approx(0.011) and won == "chosen" and p is pose and f is fit
    margin, *_ = decide_on_deformed(*args, agreed=frozenset({"slid"}))
    assert margin == pytest.approx(0.4)


def test_a_slide_agrees_when_every_support_point_lands_within_the_bound_and_its_spread_is_kept():
    from batloc.pipeline import _agreed_slides

    pts = np.random.default_rng(1).normal(size=(30, 3)) * 40
    chosen = SimpleNamespace(points=pts)
    near = SimpleNamespace(points=pts + [0.0, 0.0, 0.8])
    far = SimpleNamespace(points=np.vstack([pts[:-1], pts[-1:] + [0.0, 2.0, 0.0]]))  # one point 2 mm off
    cfg = CoarseConfig()
    names, spread = _agreed_slides([("near", None), ("far", None)], [near, far], chosen, cfg)
    assert names == frozenset({"near"})
    np.testing.assert_allclose(spread, 0.8)
    names, spread = _agreed_slides([("far", None)], [far], chosen, cfg)
    assert names == frozenset() and spread is None


@pytest.mark.slow
@pytest.mark.parametrize("index,max_ok_mm", [
    (13, 0.6),   # refused at a margin of 0.011 by the chosen pose slid 18.5 mm (its stack 18 mm longer)
    (102, 1.2),  # refused at 0.017 by an end-for-end rival slid 24 mm that the deformed check did not fit
])
def test_a_stack_on_its_side_is_not_refused_for_its_own_slides(index, max_ok_mm):
    # campaign 4848 (held out until the eighteenth session): prismatic stacks lying on their side,
    # no fixture, the up direction found
    from batloc.campaign import draw_case, run_case

    spec = draw_case(4848, index)
    assert (spec.kind, spec.orientation, spec.fixture) == ("prismatic", "horizontal", "none")
    rec = run_case(spec, up_given=False)
    assert rec["verdict"] in ("correct", "partial"), rec["reasons"]
    assert rec["quality"]["flip_margin"] >= 0.05
    assert rec["n_ok"] >= 20 and rec["max_ok_error_mm"] < max_ok_mm


def test_the_ambiguity_message_names_the_closest_rival_that_counts():
    # an agreed slide is not the rival the message speaks of: the next one is
    from batloc.pipeline import _closest_rival_about_up

    slid = Rival(_shift([0.0, 0.0, 18.0]), 1, "slid", 0.0)
    over = Rival(rot_z(180.0), 0, "upside down", 0.01)
    turned = Rival(rot_z(180.0), 1, "end for end", 0.02)
    coarse = SimpleNamespace(rivals=(slid, over, turned), placement=1)
    fitted = SimpleNamespace(decided="chosen", agreed=frozenset())
    assert _closest_rival_about_up(coarse, fitted)            # the slide, on the chosen face
    fitted = SimpleNamespace(decided="chosen", agreed=frozenset({"slid"}))
    assert not _closest_rival_about_up(coarse, fitted)        # the pose upside down: --reference-up tells
    coarse = SimpleNamespace(rivals=(slid, turned, over), placement=1)
    assert _closest_rival_about_up(coarse, fitted)            # end for end on the same face
    assert not _closest_rival_about_up(coarse, SimpleNamespace(decided="p0:x", agreed=frozenset()))
