import dataclasses
from pathlib import Path

import pytest
import yaml

from mvs_cli.config import (
    PRESET_NAMES,
    SECTIONS,
    CameraMode,
    MatchStrategy,
    config_hash,
    load_config,
    preset_text,
    settings_of,
    to_plain,
)
from mvs_cli.errors import ConfigError


def test_every_setting_declares_doc_unit_and_allowed_values():
    """Each field of every section has a doc; every number a unit and bounds (or a set of
    values); enums, booleans and lists are checked by their type."""
    import enum
    import typing

    for section, cls in SECTIONS.items():
        settings = settings_of(cls)
        assert settings, section
        for s in settings:
            where = f"{section}.{s.key}"
            assert s.section == section and s.doc, where
            base = s.base
            if base in (int, float):
                assert s.unit or s.key == "seed", f"{where} has no unit"
                assert s.bounds is not None, f"{where} has no bounds"
            elif base is str:  # a set of values, or a file
                assert s.choices or s.unit == "path", f"{where} has no set of values"
            else:
                assert (
                    base is bool
                    or typing.get_origin(base) is tuple
                    or (isinstance(base, type) and issubclass(base, enum.Enum))
                ), where
            # the default itself is allowed (a section of defaults validates)
        cls()


@pytest.mark.parametrize(
    "section, key, bad, rule",
    [
        ("sfm", "ba_max_iterations", 0, ">= 1"),
        ("depth", "num_workers", -7, ">= 1"),
        ("match", "max_num_matches", -1, ">= 16"),
        ("fuse", "max_memory_mb", float("inf"), "finite"),
        ("fuse", "voxel_size", 0.0, "> 0"),
        ("undistort", "min_scale", 5.0, "<= max_scale"),
        ("depth", "window_step_px", 9, "<= window_radius_px"),
        ("fuse", "block_resolution", 12, "one of 4, 8, 16, 32"),
        ("mesh", "target_faces", 2, ">= 4"),
        ("features", "camera_model", "FISHEYE", "one of SIMPLE_PINHOLE"),
    ],
)
def test_out_of_range_settings_are_refused_naming_key_and_rule(section, key, bad, rule):
    with pytest.raises(ConfigError) as e:
        load_config(overrides={section: {key: bad}})
    assert f"{section}.{key} = " in str(e.value) and rule in str(e.value)


def test_none_means_not_set():
    cfg = load_config()
    assert cfg.fuse.voxel_size is None and cfg.fuse.bbox is None
    assert cfg.mesh.target_faces is None and cfg.depth.num_workers is None
    assert cfg.features.num_threads is None
    assert cfg.sfm.num_threads == 1  # one solver thread: the same model on every run
    # and a YAML null sets it back
    assert load_config(overrides={"fuse": {"voxel_size": 0.01}}).fuse.voxel_size == 0.01


def test_worker_counts_do_not_change_the_hash():
    a = load_config().depth
    b = load_config(overrides={"depth": {"num_workers": 1}}).depth
    c = load_config(overrides={"depth": {"seed": 1}}).depth
    assert config_hash(a) == config_hash(b) != config_hash(c)
    # the fusion engine: colmap adds COLMAP's fusion as a stage of its own, our volume is the same
    tsdf, colmap = load_config().fuse, load_config(overrides={"fuse": {"engine": "colmap"}}).fuse
    assert config_hash(tsdf) == config_hash(colmap)
    assert config_hash(load_config().sfm) != config_hash(
        load_config(overrides={"sfm": {"engine": "pycolmap"}}).sfm
    )


def test_option_labels_name_the_flag():
    with pytest.raises(ConfigError, match=r"^--max-ratio = 1.5 must be in \(0, 1\]$"):
        load_config(
            overrides={"match": {"max_ratio": 1.5}}, labels={("match", "max_ratio"): "--max-ratio"}
        )
    with pytest.raises(ConfigError, match=r"^--seed: expected an integer"):
        load_config(overrides={"sfm": {"seed": "x"}}, labels={("sfm", "seed"): "--seed"})


def test_pick_builds_algorithm_settings_from_a_section():
    from mvs_cli.dense.filtering import FilterSettings
    from mvs_cli.dense.patchmatch import PatchMatchParams
    from mvs_cli.stages.depth import filter_settings, patchmatch_params

    cfg = load_config(overrides={"depth": {"geom_max_error_px": 2.5, "coarse_refinements": 1}})
    fs = filter_settings(cfg.depth)
    assert isinstance(fs, FilterSettings) and fs.max_error_px == 2.5
    assert fs.max_rel_depth == cfg.depth.geom_max_rel_depth
    pm = patchmatch_params(cfg.depth)
    assert pm.coarse_refinements == 1 and pm.window_radius_px == cfg.depth.window_radius_px
    # the kernels' own defaults are the config's defaults
    assert patchmatch_params(load_config(None).depth) == PatchMatchParams()
    assert filter_settings(load_config(None).depth) == FilterSettings()


def test_configs_are_frozen():
    cfg = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.features.max_num_features = 3  # type: ignore[misc]


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_load_and_hold_only_known_keys(name):
    text = preset_text(name)
    data = yaml.safe_load(text) or {}
    assert set(data) <= set(SECTIONS)
    cfg = load_config(name)
    for section, values in data.items():
        for key, value in (values or {}).items():
            assert to_plain(getattr(getattr(cfg, section), key)) == value, (name, section, key)


def test_fast_preset_overrides_defaults():
    assert load_config("fast").features.max_image_size_px < load_config().features.max_image_size_px


def test_precedence_preset_file_flags(tmp_path: Path):
    f = tmp_path / "c.yaml"
    f.write_text("features:\n  max_num_features: 1000\n  max_image_size_px: 800\n")
    cfg = load_config("fast", f, {"features": {"max_num_features": 500, "root_sift": None}})
    assert cfg.features.max_num_features == 500  # flag beats file
    assert cfg.features.max_image_size_px == 800  # file beats preset
    assert cfg.match.max_num_matches == 8192  # preset beats default
    assert cfg.features.root_sift is True  # None = flag not given


def test_unknown_key_names_key_and_file(tmp_path: Path):
    f = tmp_path / "typo.yaml"
    f.write_text("features:\n  max_featurs: 10\n")
    with pytest.raises(ConfigError, match=r"typo\.yaml.*features\.max_featurs"):
        load_config(None, f)


@pytest.mark.parametrize(
    "text, hint",
    [
        ("depth:\n  num_source: 3\n", "(did you mean depth.num_sources?)"),
        ("depth:\n  voxel_size: 0.1\n", "(did you mean fuse.voxel_size?)"),
        ("depth:\n  zzz: 1\n", ""),
    ],
)
def test_an_unknown_key_suggests_the_nearest(tmp_path: Path, text: str, hint: str):
    f = tmp_path / "typo.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(None, f)
    key = text.split("\n")[1].split(":")[0].strip()
    assert str(e.value) == f"{f}: unknown key depth.{key}" + (f" {hint}" if hint else "")


def test_unknown_section(tmp_path: Path):
    f = tmp_path / "c.yaml"
    f.write_text("featurez: {}\n")
    with pytest.raises(ConfigError, match="unknown section 'featurez'"):
        load_config(None, f)


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("features:\n  max_num_features: many\n", "expected an integer"),
        ("features:\n  root_sift: 3\n", "expected true or false"),
        ("match:\n  strategy: random\n", "not one of auto, exhaustive, sequential, retrieval"),
        ("match:\n  max_ratio: 1.5\n", r"match.max_ratio = 1.5 must be in \(0, 1\]"),
        ("features:\n  camera_model: FISH\n", "features.camera_model"),
        ("features: [1, 2]\n", "must be a mapping"),
        ("features: {a: [\n", "not valid YAML"),
    ],
)
def test_bad_values_are_errors(tmp_path: Path, text: str, pattern: str):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=pattern):
        load_config(None, f)


def test_missing_config_file(tmp_path: Path):
    with pytest.raises(ConfigError, match="--config: file not found"):
        load_config(None, tmp_path / "nope.yaml")


def test_types_are_coerced():
    cfg = load_config(
        overrides={
            "features": {"camera_params": "500, 500,320,240", "camera_mode": "per_image"},
            "match": {"strategy": "retrieval", "max_ratio": 1},
        }
    )
    assert cfg.features.camera_params == (500.0, 500.0, 320.0, 240.0)
    assert cfg.features.camera_mode is CameraMode.PER_IMAGE
    assert cfg.match.strategy is MatchStrategy.RETRIEVAL
    assert type(cfg.match.max_ratio) is float and cfg.match.max_ratio == 1.0


def test_hash_changes_with_settings():
    a, b = load_config().features, load_config("fast").features
    assert config_hash(a) != config_hash(b)
    assert config_hash(a) == config_hash(load_config().features)


def test_resolved_config_round_trips_through_yaml(tmp_path: Path):
    cfg = load_config("high", None, {"features": {"camera_params": "1,2,3,4"}})
    f = tmp_path / "resolved.yaml"
    f.write_text(yaml.safe_dump(to_plain(cfg)))
    assert load_config(None, f) == cfg
