"""NAVSIM split YAMLs (read real-format files, write what NAVSIM can read) and dataset path resolution."""

import re
from pathlib import Path

import pytest
import yaml

from navsim_io.paths import REPO_ROOT, DatasetPaths, default_synthetic_root, resolve_maps_root
from navsim_io.scene import SceneFilter
from navsim_io.splits import SplitFormatError, read_split, write_split

# The head of NAVSIM's own navmini split, verbatim in format (double-quoted lists, blank lines, one-space indent).
NAVMINI_SPLIT = "defaults:\n  - scene_filter: navmini\n\ndata_split: mini"
NAVMINI_FILTER = """_target_: navsim.common.dataclasses.SceneFilter
_convert_: 'all'

num_history_frames: 4
num_future_frames: 10
frame_interval: null
has_route: true

max_scenes: null
log_names:
  - "2021.07.24.20.37.45_veh-17_00015_00375"
  - "2021.06.08.12.54.54_veh-26_04262_04732"

tokens:
 - "6774548111cb5ba4"
 - "09b2b571bb63520c"
 - 0123456789012345
 - 1234e56789012345
"""
# NAVSIM v2 style: unquoted _convert_, v2 fields, a list stored in the split file and referenced by interpolation.
TWO_STAGE_SPLIT = "defaults:\n  - scene_filter: warm\ndata_split: test\nreactive_all_mapping:\n- [a, b, [[c, d]]]\n"
TWO_STAGE_FILTER = """_target_: navsim.common.dataclasses.SceneFilter
_convert_: all
num_history_frames: 4
num_future_frames: 8
frame_interval: 1
has_route: true
max_scenes: null
include_synthetic_scenes: true
all_mapping: ${train_test_split.reactive_all_mapping}
tokens:
- '0dc54a8c8203567b'
reactive_synthetic_initial_tokens:
- '0395128411941228f'
"""


def _write(root: Path, name: str, split: str, scene_filter: str, filter_name: str | None = None):
    (root / "scene_filter").mkdir(parents=True, exist_ok=True)
    (root / f"{name}.yaml").write_text(split)
    (root / "scene_filter" / f"{filter_name or name}.yaml").write_text(scene_filter)


def test_reads_navsim_format_and_keeps_tokens_as_strings(tmp_path):
    _write(tmp_path, "navmini", NAVMINI_SPLIT, NAVMINI_FILTER)
    data_split, scene_filter = read_split(tmp_path, "navmini")
    assert data_split == "mini"
    assert (scene_filter.num_history_frames, scene_filter.num_future_frames) == (4, 10)
    assert scene_filter.frame_interval == 14 and scene_filter.has_route and scene_filter.max_scenes is None
    assert scene_filter.log_names == ["2021.07.24.20.37.45_veh-17_00015_00375",
                                      "2021.06.08.12.54.54_veh-26_04262_04732"]
    assert scene_filter.tokens == ["6774548111cb5ba4", "09b2b571bb63520c", "0123456789012345", "1234e56789012345"]


def test_reads_v2_two_stage_fields_and_interpolation(tmp_path):
    _write(tmp_path, "warm_two_stage", TWO_STAGE_SPLIT, TWO_STAGE_FILTER, filter_name="warm")
    data_split, scene_filter = read_split(tmp_path, "warm_two_stage")
    assert data_split == "test" and scene_filter.include_synthetic_scenes
    assert scene_filter.all_mapping == [["a", "b", [["c", "d"]]]]
    assert scene_filter.reactive_synthetic_initial_tokens == ["0395128411941228f"]


def test_write_read_round_trip_and_navsim_shape(tmp_path):
    scene_filter = SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True,
                               max_scenes=None, log_names=["log_a", "log_b"],
                               tokens=["0123456789012345", "1e10000000000000", "abcdef0123456789"])
    write_split(tmp_path, "synthetic_navtest", "test", scene_filter)
    assert read_split(tmp_path, "synthetic_navtest") == ("test", scene_filter)
    split_yaml = yaml.safe_load((tmp_path / "synthetic_navtest.yaml").read_text())
    assert split_yaml == {"defaults": [{"scene_filter": "synthetic_navtest"}], "data_split": "test"}
    text = (tmp_path / "scene_filter" / "synthetic_navtest.yaml").read_text()
    body = yaml.safe_load(text)
    assert body["_target_"] == "navsim.common.dataclasses.SceneFilter" and body["_convert_"] == "all"
    assert "include_synthetic_scenes" not in body  # v1.1's SceneFilter has no such field
    assert "- '1e10000000000000'" in text  # quoted, so YAML 1.2 / OmegaConf cannot read it as a float


def test_split_errors_name_file_and_key(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.yaml: split file does not exist"):
        read_split(tmp_path, "nope")
    _write(tmp_path, "a", "data_split: test\n", NAVMINI_FILTER)
    with pytest.raises(SplitFormatError, match=re.escape(f"{tmp_path / 'a.yaml'}: key 'defaults' must contain")):
        read_split(tmp_path, "a")
    _write(tmp_path, "b", "defaults:\n  - scene_filter: b\n", NAVMINI_FILTER)
    with pytest.raises(SplitFormatError, match=r"b\.yaml: key 'data_split' \(a string\) is missing"):
        read_split(tmp_path, "b")
    _write(tmp_path, "c", NAVMINI_SPLIT.replace("navmini", "c"), NAVMINI_FILTER + "num_frames: 3\n")
    with pytest.raises(SplitFormatError, match=r"scene_filter/c\.yaml: unknown SceneFilter field 'num_frames'"):
        read_split(tmp_path, "c")
    _write(tmp_path, "d", NAVMINI_SPLIT.replace("navmini", "d"), NAVMINI_FILTER.replace("SceneFilter", "Scene"))
    with pytest.raises(SplitFormatError, match=r"d\.yaml: key '_target_' must be"):
        read_split(tmp_path, "d")
    _write(tmp_path, "e", NAVMINI_SPLIT.replace("navmini", "e"), NAVMINI_FILTER.replace("frame_interval: null",
                                                                                         "frame_interval: 0"))
    with pytest.raises(SplitFormatError, match=r"e\.yaml: invalid SceneFilter \(.*frame_interval must be >= 1"):
        read_split(tmp_path, "e")
    _write(tmp_path, "f", NAVMINI_SPLIT.replace("navmini", "f"), "tokens: [unclosed\n")
    with pytest.raises(SplitFormatError, match=r"f\.yaml: not valid YAML"):
        read_split(tmp_path, "f")


def test_dataset_paths_precedence(tmp_path):
    env = {"OPENSCENE_DATA_ROOT": "/data/navsim", "NUPLAN_MAPS_ROOT": "/data/maps", "NAVSIM_EXP_ROOT": "/exp"}
    paths = DatasetPaths.resolve("trainval", env=env)
    assert paths.navsim_logs == Path("/data/navsim/navsim_logs/trainval")
    assert paths.sensor_blobs == Path("/data/navsim/sensor_blobs/trainval")
    assert (paths.maps_root, paths.exp_root, paths.uses_default_data) == (Path("/data/maps"), Path("/exp"), False)
    explicit = DatasetPaths.resolve("test", data_root=tmp_path, maps_root=tmp_path / "m", exp_root=tmp_path / "x",
                                    splits_dir=tmp_path / "s", env=env)
    assert (explicit.data_root, explicit.maps_root, explicit.exp_root, explicit.splits_dir) == (
        tmp_path, tmp_path / "m", tmp_path / "x", tmp_path / "s")
    default = DatasetPaths.resolve("navtest", env={})
    assert default.uses_default_data and default.data_root == REPO_ROOT / "data" / "synthetic"
    assert default.maps_root == default.data_root / "maps" and default.splits_dir == default.data_root / "splits"
    assert default.exp_root == REPO_ROOT / "exp"
    assert (REPO_ROOT / "navsim_io" / "paths.py").is_file()
    assert default_synthetic_root({"DEMO_E2E_DATA": str(tmp_path)}) == tmp_path
    assert DatasetPaths.resolve("x", env={"DEMO_E2E_DATA": str(tmp_path)}).maps_root == tmp_path / "maps"
    assert resolve_maps_root(None, env={"NUPLAN_MAPS_ROOT": "/m"}) == Path("/m")
    assert resolve_maps_root(tmp_path, env={"NUPLAN_MAPS_ROOT": "/m"}) == tmp_path


def test_yaml_tags_are_refused_with_file_and_line_and_never_run(tmp_path):
    marker = tmp_path / "pwned"
    _write(tmp_path, "g", NAVMINI_SPLIT.replace("navmini", "g").replace(
        "data_split: mini", f"data_split: !!python/object/apply:os.mkdir ['{marker}']"), NAVMINI_FILTER)
    with pytest.raises(SplitFormatError, match=re.escape(
            f"{tmp_path / 'g.yaml'}: YAML tag '!!python/object/apply:os.mkdir' at line 4 is not allowed")):
        read_split(tmp_path, "g")
    _write(tmp_path, "h", NAVMINI_SPLIT.replace("navmini", "h"),
           NAVMINI_FILTER.replace(' - "09b2b571bb63520c"', " - !!python/name:os.system 09b2b571bb63520c"))
    with pytest.raises(SplitFormatError, match=r"scene_filter/h\.yaml: YAML tag '!!python/name:os\.system' at line 16"):
        read_split(tmp_path, "h")
    assert not marker.exists()


def test_scene_filter_field_types_name_file_field_and_line(tmp_path):
    _write(tmp_path, "i", NAVMINI_SPLIT.replace("navmini", "i"),
           NAVMINI_FILTER.replace("num_history_frames: 4", "num_history_frames: four"))
    with pytest.raises(SplitFormatError, match=re.escape(
            f"{tmp_path / 'scene_filter' / 'i.yaml'}: invalid SceneFilter (SceneFilter.num_history_frames must be "
            "an int, got str 'four') at line 4, field 'num_history_frames'")):
        read_split(tmp_path, "i")
    _write(tmp_path, "j", NAVMINI_SPLIT.replace("navmini", "j"), NAVMINI_FILTER.replace("has_route: true",
                                                                                         "has_route: 2"))
    with pytest.raises(SplitFormatError, match=r"j\.yaml: invalid SceneFilter \(SceneFilter\.has_route must be true "
                                               r"or false, got int 2\) at line 7, field 'has_route'"):
        read_split(tmp_path, "j")
    _write(tmp_path, "k", NAVMINI_SPLIT.replace("navmini", "k"), NAVMINI_FILTER.replace(
        ' - "09b2b571bb63520c"', " - {token: 09b2b571bb63520c}"))
    with pytest.raises(SplitFormatError, match=r"k\.yaml: key 'tokens' \(line 14\) must be a list of strings; "
                                               r"entry 1 is dict"):
        read_split(tmp_path, "k")
    _write(tmp_path, "l", NAVMINI_SPLIT.replace("navmini", "l"), NAVMINI_FILTER + "has_route: false\n")
    with pytest.raises(SplitFormatError, match=r"l\.yaml: key 'has_route' at line 19 is repeated \(first at line 7\)"):
        read_split(tmp_path, "l")
