"""The twin's real-cell variants (issue 12): CAD export frame, horizontal stack, fixtures in contact,
the cylindrical-cell family, true deformed normals, variant draws and ``batloc simulate``."""
from __future__ import annotations

import csv
import itertools
import json

import numpy as np
import pytest

from batloc import io
from batloc.cli import main
from batloc.sim import (
    VARIANTS,
    ModuleSpec,
    SimConfig,
    draw_variant,
    simulate_case,
    small_case,
    split_variant,
    variant_by_name,
)
from batloc.sim._camera import make_scene
from batloc.sim._variants import EXPORT_FRAMES, FIXTURES, KINDS, ORIENTATIONS
from batloc.transforms import apply, is_rigid, rot_z

FAST = dict(stride=12, n_views=4)


def _dist(V, F, pts):
    import open3d as o3d

    return make_scene([(V, F)]).compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def _module_object(case):
    """The deformed module's (V, F) in the object frame."""
    V, F = case.deformed_mesh
    return apply(case.reference_to_object, V), F


def _surface_samples(V, F, n=30000, seed=0):
    """Vertices, centroids and ``n`` area-uniform random points of a mesh (k, 3)."""
    rng = np.random.default_rng(seed)
    tri = V[F]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(F), n, p=area / area.sum())
    r = rng.dirichlet([1, 1, 1], n)
    return np.concatenate([V, tri.mean(axis=1), np.einsum("kj,kjd->kd", r, tri[pick])])


def _depth_inside(case, pts):
    """For points (k, 3) in the object frame: how deep (mm, >= 0) each lies inside the deformed
    module (signed distance to every closed part near it; 0 outside)."""
    import open3d as o3d

    V, F = _module_object(case)
    depth = np.zeros(len(pts))
    q = o3d.core.Tensor(np.asarray(pts, np.float32))
    lo, hi = pts.min(axis=0) - 1, pts.max(axis=0) + 1
    for p in range(len(case.part_names)):
        Fp = F[case.reference_part_ids == p]
        Vp = V[np.unique(Fp)]
        if np.any(Vp.max(axis=0) < lo) or np.any(Vp.min(axis=0) > hi):
            continue
        sd = make_scene([(V, Fp)]).compute_signed_distance(q).numpy()
        depth = np.maximum(depth, -sd)
    return depth


# --- export frame -------------------------------------------------------------------------------

@pytest.fixture(scope="module", params=["pouch", "cylindrical"])
def frames(request):
    kw = dict(kind=request.param, **FAST, fixture="jaws")
    return small_case(11, export_frame="canonical", **kw), small_case(11, export_frame="random", **kw)


def test_random_export_frame_maps_onto_the_module_by_the_recorded_transform(frames):
    can, ran = frames
    E = ran.canonical_to_reference
    assert is_rigid(E) and np.array_equal(can.canonical_to_reference, np.eye(4))
    angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    assert angle > 1.0 and 0 < np.linalg.norm(E[:3, 3]) <= 500.0
    np.testing.assert_allclose(ran.reference_mesh[0], apply(E, can.reference_mesh[0]), atol=1e-9)
    np.testing.assert_array_equal(ran.reference_mesh[1], can.reference_mesh[1])
    np.testing.assert_allclose(ran.points.xyz, apply(E, can.points.xyz), atol=1e-9)
    np.testing.assert_allclose(ran.points.normals, can.points.normals @ E[:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(ran.points_deformed, apply(E, can.points_deformed), atol=1e-9)
    # the exported CAD, through the true reference_to_camera, lands where the canonical one does
    err = np.linalg.norm(apply(ran.reference_to_camera, ran.reference_mesh[0])
                         - apply(can.reference_to_camera, can.reference_mesh[0]), axis=1)
    assert err.max() < 1e-6
    np.testing.assert_allclose(ran.canonical_to_object, can.reference_to_object, atol=1e-9)
    np.testing.assert_array_equal(ran.params["true"]["canonical_to_reference"], E)


def test_truth_is_the_same_physical_truth_in_any_export_frame(frames):
    can, ran = frames
    for f in ("robot", "camera", "object", "normal_robot", "normal_camera", "normal_object", "visible"):
        np.testing.assert_array_equal(getattr(ran.truth, f), getattr(can.truth, f))
    np.testing.assert_array_equal(ran.scan.points, can.scan.points)
    np.testing.assert_allclose(apply(ran.reference_to_object, ran.points_deformed), ran.truth.object, atol=1e-9)
    np.testing.assert_allclose(ran.deform(ran.points.xyz), ran.points_deformed, atol=1e-9)
    # noise-free module returns lie on the exported deformed mesh through the true poses
    Vd, Fd = ran.deformed_mesh
    o2c, r2o = ran.object_to_camera, ran.reference_to_object
    for (a, _), clean, m in list(zip(ran.views, ran.view_clean, ran.view_is_module))[::2]:
        p_ref = apply(np.linalg.inv(o2c @ rot_z(a) @ r2o), clean[m][::20])
        assert np.max(_dist(Vd, Fd, p_ref)) < 0.01


# --- fixtures -----------------------------------------------------------------------------------

CONTACT = list(itertools.product(["vertical", "horizontal"], ["jaws", "base_block", "pallet_jaws"]))


@pytest.fixture(scope="module", params=CONTACT, ids=["-".join(p) for p in CONTACT])
def held(request):
    orientation, fixture = request.param
    return small_case(3, "pouch", **FAST, orientation=orientation, fixture=fixture, export_frame="random")


def test_contact_fixtures_touch_the_module_and_never_enter_it(held):
    Vm, Fm = _module_object(held)
    Vf, Ff = held.fixture_mesh
    gap = min(_dist(Vf, Ff, Vm).min(), _dist(Vm, Fm, Vf).min())
    assert gap < 0.5, f"fixture {held.variant['fixture']} is {gap:.3f} mm from the module"
    samples = _surface_samples(Vf, Ff)
    assert _depth_inside(held, samples).max() < 0.01
    # the check can fail: fixture points pushed 1 mm into the contact face read as inside
    near = _dist(Vm, Fm, samples) < 1e-3
    kinds = np.asarray(held.part_kinds)
    assert near.sum() > 10
    centre = Vm.mean(axis=0)
    inward = samples[near] + 1.0 * (centre - samples[near]) / np.linalg.norm(centre - samples[near], axis=1)[:, None]
    assert np.median(_depth_inside(held, inward)) > 0.2
    assert set(held.fixture_part_names) <= {"base_block", "jaw_0", "jaw_1"} and kinds[0] == "end_plate_bottom"


def test_module_stands_on_the_block_and_jaws_grip_what_does_not_move(held):
    Vm, _ = _module_object(held)
    base = held.params["fixture"]["base_mm"]
    assert Vm[:, 2].min() == pytest.approx(base, abs=1e-6)
    Vf, Ff = held.fixture_mesh
    names = np.asarray(held.fixture_part_names)[held.fixture_part_ids]
    if "base_block" in held.fixture_part_names:
        assert 15.0 <= base <= 40.0
        blk = Vf[np.unique(Ff[names == "base_block"])]
        assert blk[:, 2].max() == pytest.approx(base, abs=1e-6) and blk[:, 2].min() == pytest.approx(0.0, abs=1e-6)
        # larger than the module by 10 mm or more each side (in the stand frame's axes: undo the yaw)
        R = rot_z(-held.params["yaw_deg"])
        b, m = apply(R, blk), apply(R, Vm)
        assert np.all(b.min(axis=0)[:2] <= m.min(axis=0)[:2] - 10 + 1e-6)
        assert np.all(b.max(axis=0)[:2] >= m.max(axis=0)[:2] + 10 - 1e-6)
    else:
        assert base == 0.0
    if "jaw_0" in held.fixture_part_names:
        kinds = np.asarray(held.part_kinds)[held.reference_part_ids]
        _, Fm = held.deformed_mesh
        Vm_obj = Vm
        for jaw in ("jaw_0", "jaw_1"):
            Vj = Vf[np.unique(Ff[names == jaw])]
            touching = set()
            for k in np.unique(kinds):
                if _dist(Vm_obj, Fm[kinds == k], Vj).min() < 1e-3:
                    touching.add(k)
            allowed = {"end_plate_bottom"} if held.config.orientation == "vertical" else \
                {"end_plate_bottom", "end_plate_top"}
            assert touching and touching <= allowed, (jaw, touching)


def test_fixture_turns_with_the_table_and_hides_what_it_covers(held):
    Vf, Ff = held.fixture_mesh
    o2c = held.object_to_camera
    a, _ = held.views[1]
    bg = held.view_clean[1][~held.view_is_module[1]]
    on_fixture = _dist(Vf, Ff, apply(np.linalg.inv(o2c @ rot_z(a)), bg)) < 0.01
    assert on_fixture.sum() > 20  # the fixture's returns at 90 deg are on the object-frame fixture mesh
    t = held.truth
    covered = _dist(Vf, Ff, t.object) < 0.5
    assert not np.any(t.visible[covered])
    assert np.all(t.hidden_by_fixture[covered])


def test_horizontal_jaws_cover_points_on_the_end_plate_face():
    c = small_case(3, "pouch", **FAST, orientation="horizontal", fixture="jaws")
    covered = _dist(*c.fixture_mesh, c.truth.object) < 0.5
    assert covered.sum() >= 3 and not c.truth.visible[covered].any()
    assert c.params["fixture"]["hidden_support_points"] >= covered.sum()


@pytest.mark.parametrize("orientation", ["vertical", "horizontal"])
def test_posts_keep_their_clearance(orientation):
    c = small_case(3, "prismatic", **FAST, orientation=orientation)
    Vm, Fm = _module_object(c)
    Vf, Ff = c.fixture_mesh
    gap = min(_dist(Vf, Ff, Vm).min(), _dist(Vm, Fm, Vf).min())
    clear = c.config.clamp_clearance_mm
    assert clear - 0.01 < gap < clear + 5.0
    assert c.fixture_part_names == ("posts",)


def test_no_fixture():
    for cfg in (dict(fixture="none"), dict(clamp=False, fixture="jaws")):
        c = small_case(3, "pouch", stride=16, n_views=2, **cfg)
        assert c.fixture_mesh is None and c.variant["fixture"] == "none"


# --- orientation --------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["pouch", "prismatic", "cylindrical"])
def test_horizontal_stack_lies_on_a_long_side_and_is_framed(kind):
    c = small_case(6, kind, **FAST, orientation="horizontal", export_frame="random")
    M = c.canonical_to_object
    stack = M[:3, 2]
    assert abs(stack[2]) < 1e-9                          # stack axis horizontal
    np.testing.assert_allclose(M[:3, 1], [0, 0, 1], atol=1e-9)  # terminal side (+y) up: not lying on it
    Vm, _ = _module_object(c)
    assert Vm[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    # the stack grows along the stack axis only, horizontally: the top end plate moved by the growth
    kinds = np.asarray(c.part_kinds)[c.reference_part_ids]
    V0 = apply(c.reference_to_object, c.reference_mesh[0])
    top = np.unique(c.deformed_mesh[1][kinds == "end_plate_top"])
    shift = Vm[top] - V0[top]
    np.testing.assert_allclose(shift, np.tile(stack * c.deformation.stack_length_change_mm, (len(top), 1)), atol=1e-9)
    # every view frames the whole module
    for a, _ in c.views:
        p_cam = apply(c.object_to_camera @ rot_z(a), Vm)
        assert c.camera.in_image(p_cam).mean() > 0.999
    assert c.truth.visible.mean() > 0.7


def test_vertical_default_frames_are_unchanged():
    c = small_case(6, "pouch", stride=16, n_views=2)
    np.testing.assert_allclose(c.canonical_to_object[:3, 2], [0, 0, 1], atol=1e-12)
    assert c.variant == {"kind": "pouch", "orientation": "vertical", "fixture": "posts", "export_frame": "canonical"}


# --- normals ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind,orientation", [("pouch", "vertical"), ("prismatic", "horizontal"),
                                              ("cylindrical", "vertical")])
def test_true_normals_are_unit_outward_and_follow_the_deformed_surface(kind, orientation):
    c = small_case(2, kind, **FAST, orientation=orientation, export_frame="random")
    t = c.truth
    for n in (t.normal_object, t.normal_camera, t.normal_robot):
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(t.normal_camera, t.normal_object @ c.object_to_camera[:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(t.normal_robot, t.normal_camera @ c.camera_to_robot[:3, :3].T, atol=1e-12)
    # outward: away from the module's centre
    Vm, Fm = _module_object(c)
    assert np.all(np.einsum("ij,ij->i", t.normal_object, t.object - Vm.mean(axis=0)) > 0)
    # within the bulge angle of the CAD normal (bulge <= 2 mm over the stack: a few degrees)
    n_cad = c.points.normals @ c.reference_to_object[:3, :3].T
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n_cad, t.normal_object), -1, 1)))
    assert ang.max() < 8.0 and (ang.max() > 0.2 or kind == "cylindrical")
    # and the deformed mesh's own facet normal where the point lies agrees to within 3 degrees
    import open3d as o3d

    prim = make_scene([(Vm, Fm)]).compute_closest_points(
        o3d.core.Tensor(t.object.astype(np.float32)))["primitive_ids"].numpy()
    a, b, d = (Vm[Fm[prim, k]] for k in range(3))
    fn = np.cross(b - a, d - a)
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    ang_mesh = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", fn, t.normal_object), -1, 1)))
    assert np.quantile(ang_mesh, 0.9) < 1.0 and ang_mesh.max() < 3.0


# --- cylindrical cells --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cyl():
    return small_case(4, "cylindrical", **FAST, export_frame="random", fixture="jaws")


def test_cylindrical_support_points_sit_on_the_cell_tops(cyl):
    s = cyl.module
    assert s.kind == "cylindrical"
    E_inv = np.linalg.inv(cyl.canonical_to_reference)
    P = apply(E_inv, cyl.points.xyz)
    weld = np.array([i.startswith("weld_r") for i in cyl.points.ids])
    assert weld.sum() == s.n_cells * s.cells_per_row
    np.testing.assert_allclose(P[:, 1], s.cell_height_mm / 2 + s.busbar_thickness_mm, atol=1e-9)
    px = s.cell_width_mm / s.cells_per_row
    xs = -s.cell_width_mm / 2 + px * (np.arange(s.cells_per_row) + 0.5)
    zs = s.end_plate_thickness_mm + s.cell_thickness_mm * (np.arange(s.n_cells) + 0.5)
    axes = np.array([(x, z) for z in zs for x in xs])
    d = np.min(np.linalg.norm(P[weld][:, None, [0, 2]] - axes[None], axis=2), axis=1)
    assert d.max() < 1e-9  # on the cap's centre
    # paths: a cut through each row's strip between its cells, in order along x
    paths = {p for p in cyl.points.paths if p}
    assert len(paths) == s.n_cells
    for p in paths:
        x = P[np.array(cyl.points.paths) == p, 0]
        assert len(x) == s.cells_per_row - 1 and np.all(np.diff(x) > 0)


def test_cylindrical_cells_are_rigid_rows_with_a_pitch_walk_and_seated_heights(cyl):
    s, d = cyl.module, cyl.deformation
    E_inv = np.linalg.inv(cyl.canonical_to_reference)
    V0, F = cyl.reference_mesh
    V0, V1 = apply(E_inv, V0), apply(E_inv, cyl.deformed_mesh[0])
    names = np.asarray(cyl.part_names)
    tops = []
    for p in np.flatnonzero(np.char.startswith(names, "cell_r")):
        v = np.unique(F[cyl.reference_part_ids == p])
        u = V1[v] - V0[v]
        np.testing.assert_allclose(u, np.tile(u[0], (len(v), 1)), atol=1e-9)  # a rigid translation
        tops.append(u[0, 1])
    tops = np.array(tops)
    assert np.all(np.abs(tops) <= cyl.config.cell_axial_mm + 1e-12) and np.ptp(tops) > 0.2  # varying cap heights
    pitch = np.diff(d.z_def)[0::2]  # rows (no gaps between them)
    assert pitch.min() >= s.cell_diameter_mm + 0.2 - 1e-9
    assert np.ptp(pitch) > 0.05  # the row pitch walks
    assert d.stack_length_change_mm == pytest.approx(np.sum((d.cell_scales - 1) * s.cell_thickness_mm), abs=1e-9)
    # welds follow their cell's cap: strip thickness above the deformed cap, everywhere
    Pd = apply(E_inv, cyl.points_deformed)
    weld = np.array([i.startswith("weld_r") for i in cyl.points.ids])
    np.testing.assert_allclose(Pd[weld, 1] - (s.cell_height_mm / 2 + tops), s.busbar_thickness_mm, atol=1e-9)
    # the geometry is not a box stack: cell side faces with slanted normals on the +-x sides
    kinds = np.asarray(cyl.part_kinds)[cyl.reference_part_ids]
    a, b, c = (V0[F[kinds == "cell", k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.mean((np.abs(n[:, 0]) > 0.3) & (np.abs(n[:, 2]) > 0.3)) > 0.3


def test_cylindrical_spec():
    s = ModuleSpec.cylindrical(6, 5, 23.5)
    assert s.cell_width_mm == pytest.approx(5 * 23.5) and s.height_mm == pytest.approx(6 * 23.5 + 20)
    with pytest.raises(ValueError):
        ModuleSpec.cylindrical(pitch_mm=20.0)  # 21 mm cells do not fit
    drawn = {ModuleSpec.draw(np.random.default_rng(i), "cylindrical").cells_per_row for i in range(8)}
    assert len(drawn) > 1
    # not drawn when no kind is asked for (seeded cases keep their modules)
    assert all(ModuleSpec.draw(np.random.default_rng(i)).kind != "cylindrical" for i in range(10))


# --- variants -----------------------------------------------------------------------------------

def test_draw_variant_covers_the_product_uniformly():
    rng = np.random.default_rng(0)
    draws = [tuple(draw_variant(rng).values()) for _ in range(3000)]
    full = set(itertools.product(KINDS, ORIENTATIONS, FIXTURES, EXPORT_FRAMES))
    assert set(draws) == full and len(full) == 60
    counts = np.array([draws.count(v) for v in full])
    assert counts.min() > 20 and counts.max() < 80  # 50 expected each
    assert len({v.name for v in VARIANTS}) == len(VARIANTS)
    for v in VARIANTS:
        assert variant_by_name(v.name) == v
    with pytest.raises(ValueError):
        variant_by_name("pouch_sideways_jaws_random")


def test_a_drawn_variant_simulates():
    v = draw_variant(np.random.default_rng(5))
    c = small_case(1, **v, stride=16, n_views=2)
    assert c.variant == v and c.params["variant"] == v
    kind, cfg = split_variant(VARIANTS[-1].overrides())
    c = simulate_case(2, config=SimConfig(**cfg, stride=16, n_views=2, calibration_captures=False), kind=kind)
    assert c.variant == VARIANTS[-1].overrides()


# --- batloc simulate ----------------------------------------------------------------------------

def test_cli_simulate_writes_fixture_and_true_normals(tmp_path, capsys):
    out = tmp_path / "c"
    rc = main(["simulate", str(out), "--seed", "3", "--kind", "cylindrical", "--orientation", "horizontal",
               "--fixture", "pallet_jaws", "--frame", "random", "--stride", "12", "--views", "3",
               "--no-calibration-captures"])
    assert rc == 0
    assert "cylindrical module" in capsys.readouterr().out
    assert (out / "fixture.stl").is_file()
    d = json.loads((out / "case.json").read_text())
    assert d["variant"] == {"kind": "cylindrical", "orientation": "horizontal", "fixture": "pallet_jaws",
                            "export_frame": "random"}
    with open(out / "truth.csv", newline="") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    assert head[:10] == ["id", "robot_x", "robot_y", "robot_z", "camera_x", "camera_y", "camera_z",
                         "object_x", "object_y", "object_z"]
    assert head[10:] == [f"normal_{fr}_{c}" for fr in ("robot", "camera", "object") for c in "xyz"]
    T = np.array([[float(v) for v in r[1:]] for r in rows[1:]])
    np.testing.assert_allclose(np.linalg.norm(T[:, 9:12], axis=1), 1.0, atol=1e-6)
    cal = io.read_calibration(out / "calibration.json")
    np.testing.assert_allclose(T[:, 12:15], T[:, 15:18] @ cal.object_to_camera[:3, :3].T, atol=1e-6)
    # the written CAD (random frame) + its true displacements, through the written true pose, is the truth
    pts = io.read_points(out / "points.csv")
    disp = np.array([d["displacement_mm"][i]["vector"] for i in pts.ids])
    r2c = np.array(d["true"]["reference_to_camera"])
    np.testing.assert_allclose(apply(r2c, pts.xyz + disp), T[:, 3:6], atol=1e-4)
    # the fixture (object frame) touches the module's truth and stands on the table
    Vf, Ff = io.read_mesh(out / "fixture.stl")
    assert Vf[:, 2].min() == pytest.approx(0.0, abs=1e-3)
    # fixture.stl absent without a fixture
    assert main(["simulate", str(tmp_path / "n"), "--fixture", "none", "--stride", "16", "--views", "2",
                 "--no-calibration-captures"]) == 0
    assert not (tmp_path / "n" / "fixture.stl").exists()


@pytest.mark.parametrize("flag,value", [("--frame", "cad"), ("--orientation", "sideways"), ("--fixture", "clamp"),
                                        ("--kind", "round")])
def test_cli_simulate_bad_variant(tmp_path, capsys, flag, value):
    assert main(["simulate", str(tmp_path / "c"), flag, value]) == 2
    err = capsys.readouterr().err
    assert flag in err and value in err and len(err.strip().splitlines()) == 1
