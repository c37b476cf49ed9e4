from pathlib import Path

import pytest

from stereourban.runner.pipeline import ConfigError, PipelineConfig, dump_config, load_config

REPO = Path(__file__).resolve().parents[1]


def test_defaults_and_sample_config_load():
    cfg = load_config(REPO / "pipelines" / "sample.toml")
    assert cfg.name == "sample"
    assert cfg.executor.jobs == 2
    assert cfg.download.max_height == 2160
    assert load_config(None) == PipelineConfig()


def test_unknown_key_is_named_with_a_suggestion(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("[download]\nmax_heigth = 720\n")
    with pytest.raises(ConfigError, match=r"x.toml: unknown config key 'download.max_heigth' \(did you mean 'download.max_height'\?\)"):
        load_config(p)


def test_unknown_table_and_wrong_type(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("[rectfy]\nfov = 90\n")
    with pytest.raises(ConfigError, match="unknown config key 'rectfy'"):
        load_config(p)
    p.write_text("[download]\nretries = 'three'\n")
    with pytest.raises(ConfigError, match="'download.retries' must be int, got 'three'"):
        load_config(p)
    p.write_text("[download]\naudio = 1\n")
    with pytest.raises(ConfigError, match="'download.audio' must be bool"):
        load_config(p)


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[download\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)


def test_int_accepted_for_float_and_round_trip(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("[download]\nbackoff_s = 3\n")
    cfg = load_config(p)
    assert cfg.download.backoff_s == 3.0 and isinstance(cfg.download.backoff_s, float)
    q = tmp_path / "y.toml"
    q.write_text(dump_config(cfg))
    assert load_config(q) == cfg
