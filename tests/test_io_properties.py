"""Property-based round trips of the readers and writers (Hypothesis)."""
import string

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra.numpy import arrays

from batloc import io
from batloc.errors import InputError

coords = arrays(np.float64, st.tuples(st.integers(2, 60), st.just(3)),
                elements=st.floats(-2000, 2000, allow_nan=False, width=32))
ids = st.lists(st.text(string.ascii_letters + string.digits + "_-", min_size=1, max_size=12),
               min_size=1, max_size=30, unique=True)
_SET = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _assert_refused_as_metres(reader, p, what):
    with pytest.raises(InputError) as e:
        reader(p)
    assert "metres" in str(e.value) and p.name in str(e.value), f"{what} must be refused as metres"


@_SET
@given(coords, st.sampled_from([".ply", ".pcd", ".xyz"]))
def test_cloud_roundtrip_or_clear_error(tmp_path, P, ext):
    p = tmp_path / f"c{ext}"
    io.write_cloud(p, P)
    if np.ptp(P, axis=0).max() < io.MIN_EXTENT_MM:
        _assert_refused_as_metres(io.read_cloud, p, "a cloud smaller than 2 mm")
    else:
        np.testing.assert_allclose(io.read_cloud(p).points, P, atol=1e-3, rtol=1e-6)


@_SET
@given(ids, st.data())
def test_points_roundtrip(tmp_path, names, data):
    xyz = data.draw(arrays(np.float64, (len(names), 3), elements=st.floats(-1e3, 1e3, allow_nan=False)))
    sp = io.SupportPoints(tuple(names), xyz)
    p = tmp_path / "p.csv"
    io.write_points(p, sp)
    w = np.round(xyz, 6)  # what the file holds
    r = np.abs(w).max() if len(w) == 1 else np.ptp(w, axis=0).max()
    if r < io.MIN_EXTENT_MM and (r > 0 or len(xyz) > 1):  # reads as metres (one point at 0 is fine)
        _assert_refused_as_metres(io.read_points, p, "support points within 2 mm")
        return
    back = io.read_points(p)
    assert back.ids == sp.ids
    np.testing.assert_allclose(back.xyz, xyz, atol=1e-5)


@_SET
@given(st.binary(min_size=1, max_size=400), st.sampled_from([".ply", ".pcd", ".xyz", ".stl", ".csv", ".json"]))
def test_garbage_never_escapes_as_another_error(tmp_path, blob, ext):
    p = tmp_path / f"g{ext}"
    p.write_bytes(blob)
    reader = {".ply": io.read_cloud, ".pcd": io.read_cloud, ".xyz": io.read_cloud, ".stl": io.read_mesh,
              ".csv": io.read_points, ".json": io.read_calibration}[ext]
    try:
        reader(p)
    except InputError as e:
        assert p.name in str(e)
