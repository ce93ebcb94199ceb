"""Camera and turntable adapters, and `batloc acquire` writing a views folder."""
from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from batloc import io
from batloc.acquisition.devices import (
    Camera,
    ManualTurntable,
    ReplayCamera,
    SimCamera,
    Turntable,
    VirtualTurntable,
    ZividCamera,
    acquire_views,
    default_angles,
)
from batloc.cli import main
from batloc.errors import InputError


@pytest.fixture(scope="module")
def twin():
    return SimCamera(seed=1, stride=16)


def test_sim_camera_is_the_twin(twin):
    from batloc.sim import small_case

    assert isinstance(twin, Camera) and isinstance(twin.table, Turntable)
    ref = small_case(1, kind=None, stride=16)
    got = list(acquire_views(twin, twin.table, twin.angles_deg))
    assert [a for a, _ in got] == [a for a, _ in ref.views] == default_angles(8)
    for (_, c), (_, r) in zip(got, ref.views):
        np.testing.assert_array_equal(c.points, r.points)


def test_acquire_replay_round_trip(twin, tmp_path):
    io.write_views(tmp_path / "src", twin.case.views)
    rc = main(["acquire", "--camera", f"replay:{tmp_path / 'src'}", "--out", str(tmp_path / "out"), "-q"])
    assert rc == 0
    a, b = io.read_views(tmp_path / "src"), io.read_views(tmp_path / "out")
    assert a.angles_deg == b.angles_deg
    for i in range(len(a)):
        np.testing.assert_array_equal(a.load(i).points, b.load(i).points)


def test_replay_subset_and_missing_angle(twin, tmp_path):
    io.write_views(tmp_path / "src", twin.case.views)
    rc = main(["acquire", "--camera", f"replay:{tmp_path / 'src'}", "--out", str(tmp_path / "out"),
               "--angles", "90,405", "-q"])  # 405 deg is the table at 45
    assert rc == 0
    assert io.read_views(tmp_path / "out").angles_deg == (90.0, 405.0)
    cam = ReplayCamera(tmp_path / "src")
    cam.table.move_to(10.0)
    with pytest.raises(InputError, match="no capture at table angle 10"):
        cam.capture()
    assert main(["acquire", "--camera", f"replay:{tmp_path / 'src'}", "--out", str(tmp_path / "o2"),
                 "--angles", "10", "-q"]) == 2
    assert not (tmp_path / "o2" / "views.json").exists()


def test_zivid_missing_sdk_is_a_clear_error(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "zivid", None)  # as where the SDK is not installed
    with pytest.raises(InputError, match=r"batloc\[zivid\]"):
        ZividCamera()
    assert main(["acquire", "--camera", "zivid", "--out", "/nonexistent/views"]) == 2
    assert "Zivid SDK" in capsys.readouterr().err
    assert main(["acquire", "--camera", "kinect", "--out", "x"]) == 2


def test_manual_turntable_asks():
    asked = []
    t = ManualTurntable(asked.append)
    assert t.move_to(45) == 45.0 and "45 deg" in asked[0]
    v = VirtualTurntable()
    assert v.move_to(-90) == -90.0


def test_zivid_adapter_makes_the_documented_sdk_calls(monkeypatch):
    """A stand-in for the SDK records the calls; the adapter turns its organized capture into a Cloud."""
    calls = []
    xyz = np.full((4, 5, 3), np.nan, np.float32)
    xyz[1:3, 1:4] = [10.0, 20.0, 700.0]
    rgba = np.full((4, 5, 4), 255, np.uint8)

    class PC:
        def copy_data(self, what):
            calls.append(f"copy_data:{what}")
            return {"xyz": xyz, "rgba": rgba}[what]

    class Cam:
        def capture_3d(self, settings):
            calls.append("capture_3d")
            return types.SimpleNamespace(point_cloud=lambda: PC())

        def disconnect(self):
            calls.append("disconnect")

    class Settings:
        Acquisition = object

        def __init__(self, acquisitions=()):
            calls.append("Settings")

    fake = types.SimpleNamespace(Application=lambda: types.SimpleNamespace(connect_camera=lambda **k: Cam()),
                                 Settings=Settings)
    monkeypatch.setitem(sys.modules, "zivid", fake)
    cam = ZividCamera()
    cloud = cam.capture()
    cam.close()
    assert cloud.points.shape == (6, 3) and np.allclose(cloud.points, [10.0, 20.0, 700.0])
    assert calls == ["Settings", "capture_3d", "copy_data:xyz", "copy_data:rgba", "disconnect"]
