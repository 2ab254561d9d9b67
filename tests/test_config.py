import pytest

from navsim_io.config import ConfigError, load_config, parse_tool_args, read_yaml

DEFAULTS = {"agent": "constant_velocity", "metric": "v1.1", "workers": 1, "shard": None,
            "model": {"lr": 0.001, "latent": False, "tokens": None}}


def test_overrides_parse_yaml_scalars_and_nested_keys():
    cfg = load_config(DEFAULTS, ["workers=4", "model.lr=1e-4", "model.latent=true", "model.tokens=[a,b]"])
    assert cfg["workers"] == 4 and cfg["model"]["lr"] == pytest.approx(1e-4)
    assert cfg["model"]["latent"] is True and cfg["model"]["tokens"] == ["a", "b"]
    assert DEFAULTS["workers"] == 1  # defaults untouched


def test_unknown_key_is_an_error_naming_it():
    with pytest.raises(ConfigError, match="model.lrr"):
        load_config(DEFAULTS, ["model.lrr=1"])
    with pytest.raises(ConfigError, match="'metric.x'"):
        load_config(DEFAULTS, ["metric.x=1"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config(DEFAULTS, ["workers"])


def test_yaml_file_with_base_and_strict_merge(tmp_path):
    (tmp_path / "base.yaml").write_text("model:\n  lr: 0.5\n")
    (tmp_path / "exp.yaml").write_text("base: base.yaml\nmetric: v2\n")
    assert read_yaml(tmp_path / "exp.yaml") == {"model": {"lr": 0.5}, "metric": "v2"}
    cfg = parse_tool_args([f"config={tmp_path / 'exp.yaml'}", "workers=2", "--shard", "1/3"], DEFAULTS, "t")
    assert cfg["metric"] == "v2" and cfg["model"]["lr"] == 0.5 and cfg["model"]["latent"] is False
    assert cfg["workers"] == 2 and cfg["shard"] == [1, 3]
    (tmp_path / "bad.yaml").write_text("nope: 1\n")
    with pytest.raises(ConfigError, match="bad.yaml: unknown config key 'nope'"):
        parse_tool_args([f"config={tmp_path / 'bad.yaml'}"], DEFAULTS, "t")


def test_shard_validation_and_help(capsys):
    with pytest.raises(ConfigError, match="0 <= i < n"):
        parse_tool_args(["--shard=3/3"], DEFAULTS, "t")
    with pytest.raises(SystemExit) as exc:
        parse_tool_args(["--help"], DEFAULTS, "Evaluate an agent.")
    assert exc.value.code == 0
    assert "Evaluate an agent." in capsys.readouterr().out
