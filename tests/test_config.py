"""Typed config: presets, `base:` inheritance, dotted overrides, errors that name the key, round trip."""
from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from dinovo_slam.config import CONFIG_DIR, Config, load_config, parse_override, preset_path, save_config
from dinovo_slam.errors import ConfigError, DinovoError

PRESETS = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def test_presets_folder_holds_the_documented_presets() -> None:
    assert {"default", "kitti", "kitti_loop", "tum", "euroc", "tartanair", "train"} <= set(PRESETS)


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_loads_and_validates(name: str) -> None:
    cfg = load_config(name)
    assert isinstance(cfg, Config)
    # validated again from its own dump: every value in the preset is in range
    assert Config.model_validate(cfg.model_dump()) == cfg


def test_no_preset_is_the_default_preset() -> None:
    assert load_config(None) == load_config("default")


def test_default_preset_values() -> None:
    cfg = load_config("default")
    assert cfg.frontend.kind == "classical"
    assert cfg.frontend.patches_per_frame == 100
    assert cfg.runtime.threads == 1  # set in default.yaml (the model's own default is 0)
    assert Config().runtime.threads == 0
    assert cfg.loop.proximity is False and cfg.loop.classical is False


def test_base_inheritance_kitti_loop_from_kitti_from_default() -> None:
    loop = load_config("kitti_loop")
    kitti = load_config("kitti")
    # only default.yaml sets runtime.threads: it reaches kitti_loop through kitti
    assert loop.runtime.threads == kitti.runtime.threads == 1
    assert loop.frontend.patches_per_frame == 100
    # kitti.yaml switches the loop off; kitti_loop.yaml switches it on again
    assert kitti.loop.proximity is False and kitti.loop.classical is False
    assert loop.loop.proximity is True and loop.loop.classical is True
    # kitti's own keys survive in the child
    assert loop.data.camera == "auto"
    # kitti_loop also refines the whole map at the end (a correction may be pending); kitti's other backend
    # keys survive the merge of the two backend sections
    assert loop.backend.final_refine == 2 and kitti.backend.final_refine == 0
    assert loop.backend.model_copy(update={"final_refine": 0}) == kitti.backend
    # the rest is the same
    assert loop.model_copy(update={"loop": kitti.loop, "backend": kitti.backend}) == kitti


def test_train_preset_overrides_default() -> None:
    cfg = load_config("train")
    assert cfg.frontend.kind == "dinovo" and cfg.frontend.selector == "grid"
    assert cfg.train.steps == 240_000 and cfg.train.lr == pytest.approx(8e-5)
    assert cfg.runtime.threads == 1  # from default


# --- dotted overrides ----------------------------------------------------------------------------------

def test_override_int_float_bool_str_null() -> None:
    cfg = load_config("default", [
        "frontend.patches_per_frame=96",
        "frontend.motion_damping=0.25",
        "frontend.ba_damping=1e-3",
        "loop.proximity=true",
        "backend.enabled=false",
        "data.camera=image_2",
        "data.end=null",
        "data.start=5",
        "frontend.kind=dinovo",
        "frontend.learned.weights=none",
    ])
    assert cfg.frontend.patches_per_frame == 96 and type(cfg.frontend.patches_per_frame) is int
    assert cfg.frontend.motion_damping == 0.25
    assert cfg.frontend.ba_damping == pytest.approx(1e-3)
    assert cfg.loop.proximity is True
    assert cfg.backend.enabled is False
    assert cfg.data.camera == "image_2"
    assert cfg.data.end is None
    assert cfg.data.start == 5
    assert cfg.frontend.learned.weights == "none"


def test_override_null_replaces_a_value_and_empty_means_null() -> None:
    assert load_config("default", ["data.end=7"]).data.end == 7
    assert load_config("default", ["data.end=7", "data.end=null"]).data.end is None
    assert load_config("default", ["data.calib=a.txt", "data.calib="]).data.calib is None


def test_later_override_wins_and_overrides_beat_the_preset() -> None:
    cfg = load_config("kitti_loop", ["loop.proximity=false", "frontend.patches_per_frame=64",
                                     "frontend.patches_per_frame=80"])
    assert cfg.loop.proximity is False and cfg.loop.classical is True
    assert cfg.frontend.patches_per_frame == 80


def test_override_number_to_string_key_is_text() -> None:
    cfg = load_config("default", ["data.camera=0", "output.dir=2024"])
    assert cfg.data.camera == "0" and cfg.output.dir == "2024"


def test_override_value_may_contain_equals_sign() -> None:
    assert load_config("default", ["data.calib=a=b.txt"]).data.calib == "a=b.txt"


def test_parse_override() -> None:
    assert parse_override("frontend.patches_per_frame=96") == (["frontend", "patches_per_frame"], 96)
    assert parse_override(" loop.proximity = true") == (["loop", "proximity"], True)
    assert parse_override("data.end=null") == (["data", "end"], None)
    assert parse_override("data.camera=image_2") == (["data", "camera"], "image_2")


@pytest.mark.parametrize("text", ["frontend.patches_per_frame", "patches_per_frame=96", "=3", "frontend.=3", ""])
def test_malformed_override_is_a_config_error(text: str) -> None:
    with pytest.raises(ConfigError, match="override"):
        load_config("default", [text])


# --- errors that name the key --------------------------------------------------------------------------

def test_config_error_is_a_package_error() -> None:
    assert issubclass(ConfigError, DinovoError)


@pytest.mark.parametrize("override, key", [
    ("frontend.nosuch=1", "frontend.nosuch"),
    ("nosuch.key=1", "nosuch.key"),          # unknown section: still the full dotted key
    ("frontend.foo.bar=1", "frontend.foo.bar"),
])
def test_unknown_override_key_names_the_full_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config("default", [override])
    assert f"unknown config key '{key}'" in str(err.value)


def test_unknown_key_in_preset_file_names_the_full_key(tmp_path: Path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("base: default\nfrontend:\n  patches_per_frme: 96\n")
    with pytest.raises(ConfigError, match=r"unknown config key 'frontend\.patches_per_frme'"):
        load_config(f)


def test_unknown_section_in_preset_file_names_the_full_key(tmp_path: Path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("fronted:\n  kind: classical\n")
    with pytest.raises(ConfigError, match=r"unknown config key 'fronted\.kind'"):
        load_config(f)


@pytest.mark.parametrize("override, key", [
    ("frontend.patches_per_frame=lots", "frontend.patches_per_frame"),
    ("runtime.threads=2.5", "runtime.threads"),
    ("loop.proximity=maybe", "loop.proximity"),
    ("frontend.kind=orb", "frontend.kind"),
    ("runtime.device=gpu", "runtime.device"),
    ("frontend.learned.dtype=float16", "frontend.learned.dtype"),
])
def test_wrong_type_names_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config("default", [override])
    assert f"'{key}'" in str(err.value)


def test_scalar_key_used_as_section_names_the_key() -> None:
    with pytest.raises(ConfigError, match=r"frontend\.kind\.x"):
        load_config("default", ["frontend.kind.x=1"])


@pytest.mark.parametrize("override, key", [
    ("frontend.patches_per_frame=0", "frontend.patches_per_frame"),
    ("frontend.patches_per_frame=100000", "frontend.patches_per_frame"),
    ("data.stride=0", "data.stride"),
    ("data.start=-1", "data.start"),
    ("frontend.motion_damping=1.5", "frontend.motion_damping"),
    ("backend.min_weight=-0.1", "backend.min_weight"),
    ("runtime.seed=-3", "runtime.seed"),
])
def test_out_of_range_names_the_key(override: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config("default", [override])
    msg = str(err.value)
    assert f"config key '{key}'" in msg
    assert override.split("=", 1)[1] in msg  # and says what it got


def test_every_bad_key_is_reported() -> None:
    with pytest.raises(ConfigError) as err:
        load_config("default", ["data.stride=0", "runtime.device=gpu"])
    assert "'data.stride'" in str(err.value) and "'runtime.device'" in str(err.value)


def test_wrong_type_in_preset_file_names_the_key(tmp_path: Path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("data:\n  stride: zero\n")
    with pytest.raises(ConfigError, match=r"config key 'data\.stride'"):
        load_config(f)


def test_assignment_is_validated() -> None:
    cfg = load_config("default")
    with pytest.raises(ValidationError, match="patches_per_frame"):
        cfg.frontend.patches_per_frame = 0


# --- presets by name and by path ------------------------------------------------------------------------

def test_unknown_preset_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError) as err:
        load_config("kitty")
    msg = str(err.value)
    assert "kitty" in msg
    for name in PRESETS:
        assert name in msg


def test_missing_yaml_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")


def test_yaml_file_path_works_as_preset(tmp_path: Path) -> None:
    f = tmp_path / "mine.yaml"
    f.write_text("base: kitti_loop\nfrontend:\n  patches_per_frame: 64\nloop:\n  classical: false\n")
    assert preset_path(f) == f and preset_path(str(f)) == f
    cfg = load_config(str(f), ["data.stride=2"])
    assert cfg.frontend.patches_per_frame == 64
    assert cfg.loop.proximity is True and cfg.loop.classical is False  # kitti_loop, then the file
    assert cfg.runtime.threads == 1  # default.yaml, three levels up
    assert cfg.data.stride == 2


def test_yaml_file_without_base_starts_from_model_defaults(tmp_path: Path) -> None:
    f = tmp_path / "bare.yml"
    f.write_text("frontend:\n  selector_cell: 5\n")
    cfg = load_config(f)
    assert cfg.frontend.selector_cell == 5 and cfg.runtime.threads == Config().runtime.threads


def test_empty_yaml_file_is_the_model_defaults(tmp_path: Path) -> None:
    f = tmp_path / "empty.yaml"
    f.write_text("")
    assert load_config(f) == Config()


def test_invalid_yaml_and_non_mapping_are_config_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("frontend: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(lst)


def test_base_cycle_is_a_config_error(tmp_path: Path) -> None:
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(f"base: {b}\n")
    b.write_text(f"base: {a}\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(a)


# --- round trip -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["default", "kitti_loop", "train"])
def test_effective_config_round_trips_through_yaml(tmp_path: Path, name: str) -> None:
    cfg = load_config(name, ["frontend.patches_per_frame=96", "data.end=40", "data.camera=0",
                             "frontend.ba_damping=2.5e-5", "output.dir=runs/x"])
    f = tmp_path / "effective.yaml"
    save_config(cfg, f)
    assert f.read_text() == cfg.to_yaml()
    back = load_config(f)
    assert back == cfg
    assert back.to_yaml() == cfg.to_yaml()


def test_training_update_steps_must_let_every_clip_frame_join() -> None:
    # 15-frame clips, 8 initial frames optimised for 8 iterations, then 7 join one per iteration: 15 needed
    assert load_config("train", ["train.update_steps=15"]).train.update_steps == 15
    with pytest.raises(ConfigError, match="init_iterations"):
        load_config("train", ["train.update_steps=14"])
    assert load_config("train", ["train.update_steps=14", "train.init_iterations=7"]).train.init_iterations == 7


def test_the_long_drive_preset_is_kitti_loop_with_a_bounded_map() -> None:
    # the settings the 4,500-frame tour is measured with (benchmarks/long_run.py)
    assert load_config("kitti_loop_long") == load_config(
        "kitti_loop", ["backend.active_keyframes=200", "backend.landmark_prior_px=200", "backend.update_every=3",
                       "backend.max_landmarks_per_frame=32", "loop.retrieval_every=3", "loop.correct_min_steps=1.0"])


# --- per-kind frontend sections ---------------------------------------------------------------------------

def test_keyframe_threshold_is_the_chosen_kinds_own() -> None:
    """The two frontends measure flow in different pixels (image vs 1/4 resolution): one key each."""
    classical = load_config("default", ["frontend.classical.keyframe_thresh=9"])
    learned = load_config("cpu_tiny")
    assert classical.frontend.keyframe_thresh == 9.0
    assert learned.frontend.keyframe_thresh == 7.5 and learned.frontend.classical.keyframe_thresh == 15.0


@pytest.mark.parametrize("override, moved_to", [
    ("frontend.lk_window=15", "frontend.classical.lk_window"),
    ("frontend.weights=none", "frontend.learned.weights"),
    ("frontend.keyframe_thresh=3", "frontend.classical.keyframe_thresh or frontend.learned.keyframe_thresh"),
])
def test_a_key_of_the_flat_frontend_section_names_where_it_went(override: str, moved_to: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config("default", [override])
    assert moved_to in str(err.value)


@pytest.mark.parametrize("preset, override, key", [
    ("default", "frontend.learned.weights=w.pt", "frontend.learned.weights"),
    ("cpu", "frontend.classical.lk_window=9", "frontend.classical.lk_window"),
])
def test_a_key_of_the_other_kind_is_an_error(preset: str, override: str, key: str) -> None:
    with pytest.raises(ConfigError, match=rf"{key}: not used by frontend.kind="):
        load_config(preset, [override])


def test_switching_kind_on_the_command_line_drops_the_presets_other_section() -> None:
    """`-c cpu_tiny --set frontend.kind=classical` runs; the learned keys it set do not follow it, and one
    given on the command line with it is still refused."""
    cfg = load_config("cpu_tiny", ["frontend.kind=classical"])
    assert cfg.frontend.kind == "classical" and cfg.frontend.learned == Config().frontend.learned
    assert cfg.frontend.patches_per_frame == 32  # the shared keys stay
    assert load_config("kitti_loop", ["frontend.kind=dinovo"]).loop.proximity is True
    with pytest.raises(ConfigError, match="frontend.learned.net"):
        load_config("cpu_tiny", ["frontend.kind=classical", "frontend.learned.net=tiny"])
