import dataclasses
from pathlib import Path

import pytest
import yaml

from mvs_cli.config import (
    PRESET_NAMES,
    CameraMode,
    FeaturesConfig,
    MatchStrategy,
    PipelineConfig,
    config_hash,
    describe,
    load_config,
    to_plain,
)
from mvs_cli.errors import ConfigError


def test_defaults_are_documented_with_units():
    for section in (FeaturesConfig, type(PipelineConfig().match)):
        for key, _default, doc in describe(section):
            assert doc, f"{section.__name__}.{key} has no doc"


def test_configs_are_frozen():
    cfg = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.features.max_num_features = 3  # type: ignore[misc]


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_load_and_hold_only_known_keys(name):
    cfg = load_config(name)
    assert isinstance(cfg, PipelineConfig)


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
        ("match:\n  strategy: random\n", "not one of exhaustive, sequential, retrieval"),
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
    assert isinstance(cfg.match.max_ratio, float)


def test_hash_changes_with_settings():
    a, b = load_config().features, load_config("fast").features
    assert config_hash(a) != config_hash(b)
    assert config_hash(a) == config_hash(load_config().features)


def test_resolved_config_round_trips_through_yaml(tmp_path: Path):
    cfg = load_config("high", None, {"features": {"camera_params": "1,2,3,4"}})
    f = tmp_path / "resolved.yaml"
    f.write_text(yaml.safe_dump(to_plain(cfg)))
    assert load_config(None, f) == cfg
