import pytest

from batloc.config import PRESETS, PipelineConfig, get_preset, load_config, resolve_config
from batloc.errors import InputError


def test_presets_are_named_instances_ordered_by_cost():
    assert set(PRESETS) == {"A", "B", "C"}
    assert all(isinstance(p, PipelineConfig) and p.name == k for k, p in PRESETS.items())
    n = [PRESETS[k].fine.n_points for k in "ABC"]
    assert n == sorted(n) and len(set(n)) == 3
    assert resolve_config(None) == PRESETS["B"] and resolve_config("c") == PRESETS["C"]
    with pytest.raises(InputError, match="unknown preset"):
        get_preset("Z")


def test_toml_overrides_nested_fields(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('preset = "A"\nstages = "rigid"\n[fine]\nn_points = 1234\n[gates]\nmax_displacement_mm = 30.0\n')
    cfg = load_config(f)
    assert cfg.name == "A" and cfg.stages == "rigid"
    assert cfg.fine.n_points == 1234 and cfg.gates.max_displacement_mm == 30.0
    assert cfg.fine.bcpd == PRESETS["A"].fine.bcpd  # untouched fields keep the preset's values
    assert cfg.model_dump(mode="json")["fine"]["n_points"] == 1234


@pytest.mark.parametrize("text,msg", [("[fine]\nn_points = -3\n", "n_points"), ("[nope]\nx = 1\n", "nope"),
                                      ("[fine\n", "TOML"), ('stages = "half"\n', "stages")])
def test_bad_config_names_the_file(tmp_path, text, msg):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(InputError, match=msg) as e:
        load_config(f)
    assert "bad.toml" in str(e.value)


def test_config_is_frozen():
    with pytest.raises(Exception):
        PRESETS["B"].fine.n_points = 3


@pytest.mark.parametrize("table,problem", [("[coarse.teaser]\nnoise_bound = 3.0\n", "noise_bound_factor"),
                                           ("[coarse.teaser.rotation_prior]\nmax_angle_deg = 4.0\n", "reference_up")])
def test_fields_the_coarse_stage_sets_are_refused(tmp_path, table, problem):
    from batloc.config import load_config
    from batloc.errors import InputError

    p = tmp_path / "c.toml"
    p.write_text(table)
    with pytest.raises(InputError, match=problem):
        load_config(p)
