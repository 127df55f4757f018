"""One declaration per setting: the parser's rules, and what is derived from the declarations."""
import argparse
import math
from dataclasses import dataclass, fields

import pytest

from plen_locate.etc.config import BorderMode, EtcConfig, config_from_mapping
from plen_locate.refocus.config import CorrelationEtcConfig, RawDepthConfig, RefocusConfig
from plen_locate.settings import (
    Setting,
    add_options,
    check_settings,
    config_from_options,
    parse_assignments,
    setting,
    settings_of,
)
from plen_locate.settings import config_from_mapping as generic_from_mapping


@dataclass(frozen=True)
class Example:
    count: int = setting(3, "A count.", minimum=1, maximum=10)
    ratio: float = setting(0.5, "A ratio.", minimum=0.0, maximum=1.0)
    positive_mm: float = setting(1.0, "Strictly positive.", minimum=0.0, exclusive_minimum=True)
    enabled: bool = setting(True, "A switch.")
    mode: BorderMode = setting(BorderMode.OFF, "An enum.")
    kind: str = setting("a", "A string with choices.", choices=("a", "b"))
    items: tuple = setting([1, 2], "A list of integers.")

    def __post_init__(self):
        check_settings(self)


def parse(**values):
    return generic_from_mapping(Example, values, source="test")


@pytest.mark.parametrize("name, value, reason", [
    ("count", True, "expected an integer"),
    ("count", 2.0, "expected an integer"),
    ("count", 11, "outside 1 .. 10"),
    ("ratio", True, "expected a number"),
    ("ratio", "0.3", "expected a number"),
    ("ratio", math.nan, "finite"),
    ("ratio", math.inf, "finite"),
    ("ratio", -0.1, "outside"),
    ("positive_mm", 0.0, "must be > 0.0"),
    ("enabled", 1, "true or false"),
    ("enabled", "yes", "true or false"),
    ("mode", "sometimes", "not one of"),
    ("kind", "c", "not one of"),
    ("items", [1, 2.5], "item"),
    ("items", 3, "expected a list"),
])
def test_one_rule_set_refuses(name, value, reason):
    with pytest.raises(ValueError, match=reason) as error:
        parse(**{name: value})
    assert str(error.value).startswith(f"test: {name}:")


def test_accepted_values_are_normalised():
    config = parse(count=4, ratio=1, positive_mm=1e-9, enabled=False, mode="weight", kind="b", items=[5])
    assert isinstance(config.ratio, float) and config.ratio == 1.0
    assert config.mode is BorderMode.WEIGHT and config.items == (5,) and config.enabled is False
    assert Example(ratio=1).ratio == 1.0 and isinstance(Example(ratio=1).ratio, float)
    import numpy as np

    from_numpy = Example(count=np.int64(4), ratio=np.float32(0.25), enabled=np.bool_(False))
    assert (type(from_numpy.count), type(from_numpy.ratio), type(from_numpy.enabled)) == (int, float, bool)
    with pytest.raises(ValueError, match="expected an integer"):
        Example(count=np.bool_(True))


def test_direct_construction_follows_the_same_rules():
    with pytest.raises(ValueError, match=r"Example\.count: expected an integer"):
        Example(count=True)
    with pytest.raises(ValueError, match=r"EtcConfig\.completion: expected true or false"):
        EtcConfig(completion=1)
    with pytest.raises(ValueError, match="RefocusConfig.bit_depth"):
        RefocusConfig(bit_depth=True)  # refocus/config.py refused bools already; ETC now too


def test_unknown_names_are_named_with_the_likely_one():
    with pytest.raises(ValueError, match=r"unknown ETC setting 'peak_treshold' \(did you mean peak_threshold\?\)"):
        config_from_mapping({"peak_treshold": 0.1})
    with pytest.raises(ValueError, match=r"'zzz'; known"):
        parse(zzz=1)


def test_set_items_are_yaml_values():
    values = parse_assignments(["peak_threshold=0.03", "completion=false", "border_mode=weight", " min_views = 4"])
    assert values == {"peak_threshold": 0.03, "completion": False, "border_mode": "weight", "min_views": 4}
    config = config_from_mapping(values)
    assert config.completion is False and config.border_mode is BorderMode.WEIGHT and config.min_views == 4
    with pytest.raises(ValueError, match="expected NAME=VALUE"):
        parse_assignments(["peak_threshold"])
    with pytest.raises(ValueError, match="finite"):
        config_from_mapping(parse_assignments(["peak_threshold=.nan"]))


def test_every_field_of_every_config_is_declared():
    from plen_driver.demo import DemoConfig
    from plen_driver.record import RecordConfig
    from plen_driver.replay_node import ReplayConfig
    from plen_driver.sim_node import SimConfig
    from plen_driver.synth.recording import RecordingConfig
    from plen_track.postprocess import PostprocessConfig
    from plen_track.tracker import TrackerConfig
    from plen_track.tracker_node import TrackerNodeConfig

    for config_type in (EtcConfig, RefocusConfig, RawDepthConfig, CorrelationEtcConfig, TrackerConfig,
                        PostprocessConfig, RecordingConfig, ReplayConfig, SimConfig, RecordConfig, DemoConfig):
        declared = [s.name for s in settings_of(config_type)]
        assert declared == [f.name for f in fields(config_type)], config_type.__name__
        defaults = config_type()
        for s in settings_of(config_type):
            assert getattr(defaults, s.name) == s.default and s.description, (config_type.__name__, s.name)
    assert [s.name for s in settings_of(TrackerNodeConfig)] == [f.name for f in fields(TrackerNodeConfig)][1:]


def test_units_come_from_the_names():
    by_name = {s.name: s for s in settings_of(EtcConfig)}
    assert by_name["centroid_radius_px"].unit == "px" and by_name["merge_z_mm"].unit == "mm"
    assert by_name["min_support"].unit == ""
    assert Setting("frame_period_s", 0.0, "").unit == "s"


def test_a_default_outside_its_own_range_is_a_declaration_error():
    with pytest.raises(TypeError, match="refused by its own declaration"):
        setting(5, "x", maximum=4)


def test_node_parameters_are_the_declarations():
    from rcl_interfaces.msg import ParameterDescriptor

    from plen_locate.common.params import descriptor
    from plen_locate.etc_node import ETC_PARAMS, PARAMS

    assert ETC_PARAMS == settings_of(EtcConfig) and set(ETC_PARAMS) <= set(PARAMS)
    spec = {s.name: s for s in ETC_PARAMS}
    d = descriptor(spec["epipolar_tolerance_px"])
    assert isinstance(d, ParameterDescriptor)
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (0.01, 5.0)
    d = descriptor(spec["min_views"])
    assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == (2, 100)
    assert "One of: off, reject" in descriptor(spec["border_mode"]).description
    assert spec["border_mode"].plain_default == "symmetric"


def test_cli_options_come_from_the_declarations():
    from plen_driver.synth.recording import RecordingConfig

    parser = argparse.ArgumentParser()
    add_options(parser, RecordingConfig, flags={"n_frames": "--frames"})
    args = parser.parse_args(["--frames", "3", "--fps", "20", "--write-npz"])
    config = config_from_options(args, RecordingConfig)
    assert (config.n_frames, config.fps, config.write_npz, config.preset) == (3, 20.0, True, "macro_f2.4")
    with pytest.raises(ValueError, match="fps"):
        config_from_options(parser.parse_args(["--fps", "nan"]), RecordingConfig)
