"""STEP/IGES reading (batloc.cad): parts made with OCP itself, written to tmp_path, read back.

Needs the optional extra ``batloc[cad]`` (scripts/setup.sh installs it); OCP is imported inside the
helpers so that the missing-extra test runs without it.
"""
from __future__ import annotations

import sys

import _cad_parts as parts
import numpy as np
import pytest

from batloc import cad
from batloc.errors import InputError
from batloc.reference import ReferenceConfig, build_reference, winding_is_outward


def _exact_volume_area(shape):
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps

    pv, pa = GProp_GProps(), GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, pv)
    BRepGProp.SurfaceProperties_s(shape, pa)
    return pv.Mass(), pa.Mass()


def _signed_volume(V, F):
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum()) / 6.0


def _edge_uses(F):
    """Directed edge counts: a watertight, consistently wound mesh uses each edge once each way."""
    a = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    b = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    directed = set(zip(a.tolist(), b.tolist()))
    return len(directed), all((j, i) in directed for i, j in directed)


def _assert_closed_outward(V, F, shape, tol):
    assert V.dtype == np.float64 and V.shape[1] == 3 and F.dtype == np.int64 and F.shape[1] == 3
    n_directed, paired = _edge_uses(F)
    assert n_directed == 3 * len(F), "an edge is used twice in the same direction"
    assert paired, "the mesh has open edges (not watertight)"
    assert winding_is_outward(V, F) == 1
    vol_exact, area = _exact_volume_area(shape)
    vol = _signed_volume(V, F)
    assert vol > 0
    # a tessellation within `tol` of the surface encloses a volume within area * tol of the exact one
    assert abs(vol - vol_exact) <= area * tol, (vol, vol_exact, area * tol)


# --------------------------------------------------------------------------- accuracy, closure, outwardness
@pytest.mark.parametrize("make", [parts.filleted_box, parts.cylinder], ids=["filleted_box", "cylinder"])
@pytest.mark.parametrize("tol", [cad.DEFAULT_CHORDAL_TOLERANCE_MM, 0.2])
def test_step_within_tolerance_watertight_outward(tmp_path, make, tol):
    shape = make()
    path = parts.write_step(shape, tmp_path / "part.step")
    V, F = cad.read_cad(path, chordal_tolerance_mm=tol)
    _assert_closed_outward(V, F, shape, tol)
    dev = cad.surface_deviation(cad.read_shape(path), tol)
    assert len(F) <= dev["n_triangles"] <= 1.01 * len(F)  # welding drops only triangles collapsed to a point
    assert np.nanmax(dev["vertices"]) < 1e-6
    for key in ("centroids", "edge_midpoints"):
        d = dev[key]
        assert not np.isnan(d).any()
        assert d.max() <= tol, (key, d.max())
        assert d.max() > 1e-4  # curved faces: the measurement sees the chords' sag


def test_finer_tolerance_means_more_triangles_and_less_error():
    shape = parts.cylinder(r=100.0, h=50.0)  # big radius: the chordal tolerance, not the angle, decides
    coarse, fine = cad.surface_deviation(shape, 0.2), cad.surface_deviation(shape, 0.01)
    assert fine["n_triangles"] > 2 * coarse["n_triangles"]
    assert fine["centroids"].max() < 0.01 < coarse["centroids"].max() <= 0.2
    side = cad.surface_deviation(shape, 0.2, curved_only=True)  # the planar caps left out
    assert 0 < side["n_triangles"] < coarse["n_triangles"]
    assert side["centroids"].min() > 0.01  # every centroid of the curved side sags off the surface


@pytest.mark.parametrize("brep_mode", [0, 1], ids=["trimmed_surfaces", "brep"])
def test_iges_reads_watertight_outward(tmp_path, brep_mode):
    shape = parts.filleted_box()
    path = parts.write_iges(shape, tmp_path / "part.igs", brep_mode=brep_mode)
    V, F = cad.read_cad(path)
    _assert_closed_outward(V, F, shape, cad.DEFAULT_CHORDAL_TOLERANCE_MM)


def test_reversed_faces_flip_the_winding():
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox

    box = BRepPrimAPI_MakeBox(10.0, 20.0, 30.0).Shape()
    V, F = cad.tessellate(box)
    assert _signed_volume(V, F) == pytest.approx(6000.0, rel=1e-9)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    c = V[F].mean(axis=1) - np.array([5.0, 10.0, 15.0])
    assert np.all(np.einsum("ij,ij->i", n, c) > 0)  # every triangle faces away from the box centre
    Vr, Fr = cad.tessellate(box.Reversed())
    assert _signed_volume(Vr, Fr) == pytest.approx(-6000.0, rel=1e-9)


# --------------------------------------------------------------------------- units
def test_step_in_metres_comes_out_in_mm(tmp_path):
    shape = parts.filleted_box()
    path = parts.write_step(shape, tmp_path / "metres.stp", unit="M")
    text = path.read_text()
    assert ".METRE." in text and "4.E-02" in text  # the file really holds metres
    V, F = cad.read_cad(path)
    np.testing.assert_allclose(V.min(0), [0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(V.max(0), [40, 30, 20], atol=1e-6)
    _assert_closed_outward(V, F, shape, cad.DEFAULT_CHORDAL_TOLERANCE_MM)


def test_iges_in_metres_comes_out_in_mm(tmp_path):
    path = parts.write_iges(parts.cylinder(), tmp_path / "metres.IGES", unit="M")
    assert "1HM," in path.read_text()[:2000]
    V, _ = cad.read_cad(path)
    ext = np.ptp(V, axis=0)  # the vertices lie on the circle; the extent in x, y may miss it by a chord's sag
    assert ext[2] == pytest.approx(25.0, abs=1e-6)
    assert np.all((ext[:2] <= 20 + 1e-6) & (ext[:2] >= 20 - 2 * cad.DEFAULT_CHORDAL_TOLERANCE_MM))
    assert np.hypot(V[:, 0], V[:, 1]).max() == pytest.approx(10.0, abs=1e-6)


def test_read_leaves_the_unit_setting_as_it_was(tmp_path):
    from OCP.Interface import Interface_Static

    path = parts.write_step(parts.cylinder(), tmp_path / "c.step")
    Interface_Static.SetCVal_s("xstep.cascade.unit", "M")
    try:
        V, _ = cad.read_cad(path)
        assert Interface_Static.CVal_s("xstep.cascade.unit") == "M"
    finally:
        Interface_Static.SetCVal_s("xstep.cascade.unit", "MM")
    assert np.ptp(V[:, 2]) == pytest.approx(25.0, abs=1e-6)


# --------------------------------------------------------------------------- assemblies
def test_assembly_parts_merge_at_their_placements(tmp_path):
    box, cyl = parts.filleted_box(), parts.cylinder()
    asm = parts.compound(box, parts.moved(cyl, 100.0, 0.0, 0.0), parts.moved(cyl, 0.0, 100.0, 0.0))
    V, F = cad.read_cad(parts.write_step(asm, tmp_path / "asm.step"))
    vb, ab = _exact_volume_area(box)
    vc, ac = _exact_volume_area(cyl)
    tol = cad.DEFAULT_CHORDAL_TOLERANCE_MM
    assert abs(_signed_volume(V, F) - (vb + 2 * vc)) <= (ab + 2 * ac) * tol
    assert winding_is_outward(V, F) == 1
    slack = 2 * tol  # a cylinder's extreme vertices may miss its extent by a chord's sag
    assert np.all(np.abs(V.max(0) - [110, 110, 25]) <= slack) and np.all(np.abs(V.min(0) - [-10, -10, 0]) <= slack)
    # the second cylinder is its own part: its vertices sit around (0, 100)
    r = np.hypot(V[:, 0], V[:, 1] - 100.0)
    assert np.sum(r <= 10.0 + 1e-6) > 20


def test_read_is_deterministic(tmp_path):
    path = parts.write_step(parts.filleted_box(), tmp_path / "p.step")
    V1, F1 = cad.read_cad(path)
    V2, F2 = cad.read_cad(path)
    np.testing.assert_array_equal(V1, V2)
    np.testing.assert_array_equal(F1, F2)


# --------------------------------------------------------------------------- into a reference cloud
def test_reference_cloud_from_step_lies_on_the_part_with_outward_normals(tmp_path):
    r, h = 10.0, 25.0
    V, F = cad.read_cad(parts.write_step(parts.cylinder(r, h), tmp_path / "cyl.step"))
    ref = build_reference((V, F), ReferenceConfig(spacing_mm=1.0), cache_dir=None)
    P, N = ref.points, ref.normals
    assert len(P) > 300
    radial = np.hypot(P[:, 0], P[:, 1])
    side = (P[:, 2] > 0.5) & (P[:, 2] < h - 0.5) & (radial > r - 0.5)
    assert side.sum() > 100
    assert np.all(radial[side] <= r + 1e-6) and np.all(radial[side] >= r - cad.DEFAULT_CHORDAL_TOLERANCE_MM)
    outward = np.einsum("ij,ij->i", N[side, :2], P[side, :2] / radial[side, None])
    assert np.all(outward > 0.9)
    top = P[:, 2] > h - 1e-6
    assert top.sum() > 50 and np.all(N[top, 2] > 0.99)


# --------------------------------------------------------------------------- errors
def test_garbage_step_names_the_file(tmp_path):
    path = tmp_path / "garbage.step"
    path.write_text("this is not a STEP file\n" * 20)
    with pytest.raises(InputError) as e:
        cad.read_cad(path)
    assert e.value.path == path and "not a readable STEP file" in str(e.value) and "\n" not in str(e.value)


def test_step_without_shapes_names_the_file(tmp_path):
    path = tmp_path / "empty_model.stp"
    path.write_text("ISO-10303-21;\nHEADER;\nFILE_DESCRIPTION((''),'2;1');\nFILE_NAME('','',(''),(''),'','','');\n"
                    "FILE_SCHEMA(('AUTOMOTIVE_DESIGN'));\nENDSEC;\nDATA;\nENDSEC;\nEND-ISO-10303-21;\n")
    with pytest.raises(InputError) as e:
        cad.read_cad(path)
    assert e.value.path == path and "no shape" in str(e.value)


def test_garbage_iges_names_the_file(tmp_path):
    path = tmp_path / "garbage.igs"
    path.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(InputError) as e:
        cad.read_cad(path)
    assert e.value.path == path


@pytest.mark.parametrize("name, content, problem", [
    ("missing.step", None, "does not exist"),
    ("empty.step", "", "is empty"),
    ("model.dxf", "0\nSECTION\n", "unsupported CAD format"),
])
def test_bad_paths(tmp_path, name, content, problem):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    with pytest.raises(InputError, match=problem):
        cad.read_cad(path)


@pytest.mark.parametrize("kwargs", [{"chordal_tolerance_mm": 0.0}, {"chordal_tolerance_mm": float("nan")},
                                    {"angular_tolerance_deg": 0.0}, {"angular_tolerance_deg": 200.0}])
def test_bad_tolerances_name_the_file(tmp_path, kwargs):
    path = parts.write_step(parts.cylinder(), tmp_path / "c.step")
    with pytest.raises(InputError) as e:
        cad.read_cad(path, **kwargs)
    assert e.value.path == path and "tolerance" in str(e.value)


def test_without_ocp_the_error_names_the_extra(tmp_path, monkeypatch):
    path = tmp_path / "model.step"
    path.write_text("ISO-10303-21;\n")
    monkeypatch.setitem(sys.modules, "OCP", None)  # `import OCP` now raises ImportError
    with pytest.raises(InputError) as e:
        cad.read_cad(path)
    assert str(e.value) == f"{path}: reading STEP/IGES needs the optional extra: pip install 'batloc[cad]'"
    assert e.value.exit_code == 2


@pytest.mark.parametrize("reverse", [False, True], ids=["as_made", "inside_out"])
def test_loose_faces_with_gaps_are_sewn_watertight_and_outward(tmp_path, reverse):
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Copy
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer

    shape = parts.filleted_box()
    faces, ex = [], TopExp_Explorer(shape, TopAbs_FACE)
    while ex.More():  # every face with its own copy of its edges, as an IGES of trimmed surfaces has them
        f = BRepBuilderAPI_Copy(ex.Current()).Shape()
        faces.append(f.Reversed() if reverse else f)
        ex.Next()
    faces[0] = parts.moved(faces[0], 0.0, 0.0, 0.002)  # a 2 um gap, as between independently trimmed surfaces
    path = parts.write_iges(parts.compound(*faces), tmp_path / "surfaces.iges", brep_mode=0)
    V, F = cad.read_cad(path)
    _assert_closed_outward(V, F, shape, cad.DEFAULT_CHORDAL_TOLERANCE_MM)


def test_reading_prints_nothing_and_restores_occt_printers(tmp_path, capfd):
    from OCP.Message import Message

    path = parts.write_step(parts.filleted_box(), tmp_path / "p.step")
    bad = tmp_path / "bad.step"
    bad.write_text("ISO-10303-21;\nHEADER;\nthis is broken\n")
    n_printers = Message.DefaultMessenger_s().Printers().Size()
    capfd.readouterr()
    cad.read_cad(path)
    with pytest.raises(InputError):
        cad.read_cad(bad)
    out, err = capfd.readouterr()
    assert out == "" and err == ""  # OCCT writes to the C++ streams: checked at the file-descriptor level
    assert Message.DefaultMessenger_s().Printers().Size() == n_printers


def test_cli_reference_reads_step(tmp_path):
    """`batloc reference part.step` goes through the io hook: a cloud on the part, exit 0; a garbage
    .step file is one line and exit 2."""
    from batloc.cli import main
    from batloc.io import read_cloud

    path = parts.write_step(parts.filleted_box(), tmp_path / "part.step")
    out = tmp_path / "ref.ply"
    assert main(["reference", str(path), "--out", str(out)]) == 0
    P = read_cloud(out).points
    assert len(P) > 100 and np.all(P.min(axis=0) >= -0.1)
    assert np.all(P.max(axis=0) <= np.array([40.0, 30.0, 20.0]) + 0.1)
    bad = tmp_path / "bad.step"
    bad.write_text("ISO-10303-21;\nthis is not a step file\n")
    assert main(["reference", str(bad), "--out", str(tmp_path / "b.ply")]) == 2
    assert not (tmp_path / "b.ply").exists()
