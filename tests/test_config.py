import re

import numpy as np
import pytest

from navsim_io.config import (
    ConfigError,
    load_config,
    load_yaml,
    parse_tool_args,
    read_yaml,
    validate_options,
)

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


def test_load_yaml_refuses_tags_repeated_keys_and_names_file_and_line(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "c.yaml"
    path.write_text(f"workers: 1\nmodel:\n  lr: !!python/object/apply:os.mkdir ['{marker}']\n")
    with pytest.raises(ConfigError, match=re.escape(f"{path}: YAML tag '!!python/object/apply:os.mkdir' at line 3 "
                                                    "is not allowed")):
        read_yaml(path)
    assert not marker.exists()
    path.write_text("workers: 1\nworkers: 2\n")
    with pytest.raises(ConfigError, match=re.escape(f"{path}: key 'workers' at line 2 is repeated (first at line 1)")):
        load_yaml(path)
    path.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match=re.escape(f"{path}: not valid YAML at line 2")):
        read_yaml(path)
    with pytest.raises(FileNotFoundError, match="nope.yaml: YAML file does not exist"):
        load_yaml(tmp_path / "nope.yaml")


def test_load_yaml_plain_features_raw_lists_and_lines(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("base: &b {lr: 1e-4, n: 2}\nmine:\n  <<: *b\n  n: 3\ntokens: [0123, 1e5, 'ab']\n"
                    "other: [0123]\nloop: &l [1, *l]\n")
    data, lines = load_yaml(path, raw_string_lists={"tokens"}, with_lines=True)
    assert data["mine"] == {"lr": 1e-4, "n": 3}  # merge keys work, explicit keys win
    assert data["tokens"] == ["0123", "1e5", "ab"] and data["other"] == [83]  # YAML 1.1 octal outside raw lists
    assert data["loop"][1] is data["loop"]  # a recursive alias is fine (visited once)
    assert lines == {"base": 1, "mine": 2, "tokens": 5, "other": 6, "loop": 7}
    (tmp_path / "empty.yaml").write_text("")
    assert load_yaml(tmp_path / "empty.yaml") is None and read_yaml(tmp_path / "empty.yaml") == {}


def test_base_chains_loop_and_type(tmp_path):
    (tmp_path / "a.yaml").write_text("base: b.yaml\nx: 1\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\ny: 2\n")
    with pytest.raises(ConfigError, match="'base' chain loops back to .*a.yaml"):
        read_yaml(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("base: 3\n")
    with pytest.raises(ConfigError, match=r"c\.yaml: 'base' must be a file name \(str\), got int 3"):
        read_yaml(tmp_path / "c.yaml")


def test_override_with_a_python_tag_is_refused():
    with pytest.raises(ConfigError, match=r"override 'workers': value '!!python/name:os.system'"):
        load_config(DEFAULTS, ["workers=!!python/name:os.system"])
    assert load_config(DEFAULTS, ["agent=[a, b"])["agent"] == "[a, b"  # unparsable YAML stays a string, as before


def test_option_checks_normalise_and_name_the_key():
    config = {"workers": 2.0, "n": np.int64(3), "lr": 1, "frac": 0, "flag": np.bool_(True), "opt": None,
              "train": {"batch_size": 1e3}}
    assert validate_options(config, {"workers": "positive_int", "n": "non_negative_int", "lr": "positive_float",
                                     "frac": "fraction", "flag": "bool", "opt": "positive_int?",
                                     "train.batch_size": "positive_int"}) is config
    assert config["workers"] == 2 and type(config["workers"]) is int
    assert config["n"] == 3 and type(config["n"]) is int
    assert config["lr"] == 1.0 and type(config["lr"]) is float
    assert config["frac"] == 0.0 and validate_options(config, {"frac": "non_negative_float"})["frac"] == 0.0
    assert config["flag"] is True and config["opt"] is None
    assert config["train"]["batch_size"] == 1000 and type(config["train"]["batch_size"]) is int
    for key, kind, message in (
            ("opt", "positive_int", "option 'opt' must be an integer >= 1, got NoneType None"),
            ("flag", "positive_int", "option 'flag' must be an integer >= 1, got bool True"),
            ("frac", "positive_float", "option 'frac' must be a finite number > 0, got float 0.0"),
            ("lr", "bool", "option 'lr' must be true or false, got float 1.0"),
            ("missing", "positive_int", "unknown config key 'missing'")):
        with pytest.raises(ConfigError, match=re.escape(message)):
            validate_options(config, {key: kind})
    with pytest.raises(ConfigError, match=re.escape("agent.yaml: option 'workers' must be an integer >= 1, got int 0")):
        validate_options({"workers": 0}, {"workers": "positive_int"}, source="agent.yaml")
    with pytest.raises(ConfigError, match="option 'train.batch_size' must be an integer >= 1"):
        validate_options({"train": {"batch_size": "big"}}, {"train.batch_size": "positive_int?"})
    with pytest.raises(ValueError, match="unknown kind 'positive'"):
        validate_options({"a": 1}, {"a": "positive"})


def test_parse_tool_args_applies_declared_checks(tmp_path):
    checks = {"workers": "positive_int", "model.lr": "positive_float", "shard": "bool?"}
    with pytest.raises(ConfigError, match=re.escape("option 'workers' must be an integer >= 1, got str 'four'")):
        parse_tool_args(["workers=four"], DEFAULTS, "t", checks=checks)
    (tmp_path / "bad.yaml").write_text("model:\n  lr: -1\n")
    with pytest.raises(ConfigError, match=re.escape("option 'model.lr' must be a finite number > 0, got int -1")):
        parse_tool_args([f"config={tmp_path / 'bad.yaml'}"], DEFAULTS, "t", checks=checks)
    cfg = parse_tool_args(["workers=3", "model.lr=1"], DEFAULTS, "t", checks=checks)
    assert cfg["workers"] == 3 and cfg["model"]["lr"] == 1.0 and type(cfg["model"]["lr"]) is float
