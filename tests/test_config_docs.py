"""Every configuration field is documented once, as ``Field(description=...)``.

The rule (docs/architecture.md, "Configuration"): every field of every pydantic config reachable
from :class:`batloc.config.PipelineConfig` carries a one-line description that says its unit
(mm, degrees, s, fraction, count, voxels, ...). Checked mechanically, and kept simple:

- a field without a description fails, named by its path (``coarse.teaser.noise_bound``);
- a description with a line break fails (one line each);
- a field whose name ends in ``_mm``, ``_deg`` or ``_s`` fails unless its description has the
  word ``mm``, ``degrees`` (or ``deg``), ``s`` (or ``seconds``) respectively.

The last test guards behaviour: the defaults of ``PipelineConfig()`` and of every preset, and
every field's bounds (gt/ge/le/lt), equal those recorded in ``config_snapshot.json``. A field
added later passes (it is not in the snapshot); a changed default or bound, or a removed field,
fails until the snapshot is rewritten on purpose::

    PYTHONPATH=src python tests/test_config_docs.py   # rewrites tests/config_snapshot.json
"""
from __future__ import annotations

import importlib
import json
import re
import sys
import typing
from pathlib import Path

from pydantic import BaseModel

from batloc.config import PRESETS, PipelineConfig

SNAPSHOT = Path(__file__).with_name("config_snapshot.json")

#: name suffix -> words, one of which the description must contain
UNIT_WORDS = {"_mm": ("mm",), "_deg": ("degrees", "deg"), "_s": ("s", "seconds")}


def _models_in(annotation) -> list[type[BaseModel]]:
    """The pydantic model classes inside a field's annotation (``X``, ``X | None``, ...)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for a in typing.get_args(annotation) for m in _models_in(a)]


def config_fields(cls: type[BaseModel] = PipelineConfig, prefix: str = ""):
    """``(path, class, name, FieldInfo)`` for every field reachable from ``cls``, depth first."""
    for name, info in cls.model_fields.items():
        path = prefix + name
        yield path, cls, name, info
        for sub in _models_in(info.annotation):
            yield from config_fields(sub, path + ".")


def _missing_unit(name: str, description: str) -> str | None:
    for suffix, words in UNIT_WORDS.items():
        if name.endswith(suffix):
            found = set(re.findall(r"[A-Za-z]+", description))
            return None if found & set(words) else f"names a unit ({suffix}) its description lacks " \
                                                   f"(one of {', '.join(words)})"
    return None


def _problems(fields) -> list[str]:
    out, seen = [], set()
    for path, cls, name, info in fields:
        if (cls, name) in seen:  # a config used twice (PreprocessConfig) is reported once
            continue
        seen.add((cls, name))
        d = info.description
        where = f"{path} ({cls.__name__}.{name})"
        if not d or not d.strip():
            out.append(f"{where}: no Field(description=...)")
        elif "\n" in d:
            out.append(f"{where}: description is more than one line")
        elif (why := _missing_unit(name, d)) is not None:
            out.append(f"{where}: {why}")
    return out


def test_the_walk_reaches_every_stage_config():
    classes = {cls.__name__ for _, cls, _, _ in config_fields()}
    assert {"PipelineConfig", "ReferenceConfig", "PlacementConfig", "PreprocessConfig", "CoarseConfig",
            "FeatureConfig", "TeaserConfig", "RotationPrior", "FineConfig", "BCPDConfig", "StackConfig",
            "LateralConfig", "ContactConfig", "UncertaintyConfig", "GateConfig"} <= classes
    paths = {p for p, *_ in config_fields()}
    assert {"coarse.teaser.rotation_prior.max_angle_deg", "fine.bcpd.beta", "reference.placement.stack_axis",
            "reference.preprocess.voxel_mm"} <= paths


def test_every_config_field_has_a_one_line_description_with_its_unit():
    problems = _problems(config_fields())
    assert not problems, "config fields to document:\n  " + "\n  ".join(problems)


def test_the_rule_catches_what_it_should():
    from pydantic import ConfigDict, Field

    class Bad(BaseModel):
        model_config = ConfigDict(frozen=True)
        plain: int = 3
        gap_mm: float = Field(1.0, description="a gap")
        tilt_deg: float = Field(1.0, description="a tilt (degrees)")
        wait_s: float = Field(1.0, description="a wait\nin s")
        limit_s: float = Field(1.0, description="a limit (mms)")  # 'mms' is not 's'

    problems = _problems(config_fields(Bad))
    assert [p.split(" ")[0] for p in problems] == ["plain", "gap_mm", "wait_s", "limit_s"], problems


def test_architecture_doc_names_every_config_class():
    """docs/architecture.md's Configuration section names each config class where it lives."""
    doc = (Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    section = doc.split("## Configuration", 1)[1].split("\n## ", 1)[0]
    for module, name in re.findall(r"`([a-z_][a-z_.]*)\.([A-Z]\w+)`", section):
        mod = importlib.import_module(f"batloc.{module}")
        assert hasattr(mod, name), f"architecture.md: batloc.{module}.{name} does not exist"
    named = set(re.findall(r"\b([A-Z]\w+)`", section))
    missing = {cls.__name__ for _, cls, _, _ in config_fields()} - named
    assert not missing, f"architecture.md's Configuration section does not name {sorted(missing)}"


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def snapshot() -> dict:
    """Defaults (``PipelineConfig()`` and every preset, JSON values) and bounds, by field path."""
    dumps = {"default": _flat(PipelineConfig().model_dump(mode="json"))}
    dumps.update({k: _flat(p.model_dump(mode="json")) for k, p in PRESETS.items()})
    bounds = {path: sorted(repr(m) for m in info.metadata) for path, _, _, info in config_fields()}
    return {"dumps": dumps, "bounds": bounds}


def test_defaults_and_bounds_are_those_recorded():
    want = json.loads(SNAPSHOT.read_text())
    have = snapshot()
    diffs = []
    for kind in ("dumps", "bounds"):
        for group, recorded in ([("", want[kind])] if kind == "bounds" else want[kind].items()):
            current = have[kind] if kind == "bounds" else have[kind].get(group, {})
            for path, value in recorded.items():
                if path not in current:
                    diffs.append(f"{kind} {group} {path}: gone")
                elif current[path] != value:
                    diffs.append(f"{kind} {group} {path}: {value!r} -> {current[path]!r}")
    assert not diffs, "configuration changed (rewrite tests/config_snapshot.json if on purpose):\n  " + \
        "\n  ".join(diffs)


if __name__ == "__main__":
    SNAPSHOT.write_text(json.dumps(snapshot(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {SNAPSHOT}", file=sys.stderr)
