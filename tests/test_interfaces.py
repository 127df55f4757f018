"""docs/interfaces.md against the code: the names, columns, fields and keys it promises are the real ones."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from plen_locate import topics

REPO = Path(__file__).resolve().parents[1]
DOC = (REPO / "docs" / "interfaces.md").read_text()


def section(title: str) -> str:
    """The text of the '## N. title' section."""
    match = re.search(rf"^## \d+\. {re.escape(title)}\n(.*?)(?=^## |\Z)", DOC, re.S | re.M)
    assert match, f"docs/interfaces.md has no section '{title}'"
    return match.group(1)


def test_every_topic_of_the_topics_module_is_documented_with_its_type():
    table = section("Topics")
    names = set(re.findall(r"`(/[a-z_/]+)`", table.split("**QoS.**")[0]))
    assert names == set(topics.PLEN_TOPICS) | {topics.DIAGNOSTICS}
    for name, type_name in ((topics.IMAGE_RAW, "sensor_msgs/Image"), (topics.PARTICLES, "sensor_msgs/PointCloud2"),
                            (topics.TRACKS, "plen_msgs/TrackArray"), (topics.FRAME_INFO, "plen_msgs/FrameInfo"),
                            (topics.TRACK_MARKERS, "visualization_msgs/MarkerArray"),
                            (topics.GROUND_TRUTH, "sensor_msgs/PointCloud2")):
        row = next(line for line in table.splitlines() if line.startswith(f"| `{name}` |"))
        assert f"| {type_name} |" in row, row


def test_cloud_fields_are_the_published_ones_in_order():
    from plen_driver.sim_node import TRUTH_DTYPE
    from plen_locate.common.clouds import PARTICLE_DTYPE

    text = section("Messages")
    particles = text.split("### /plen/particles")[1].split("###")[0]
    documented = [name for cell in re.findall(r"^\| (`[^|]+`) \|", particles, re.M)
                  for name in re.findall(r"`(\w+)`", cell)]
    assert documented == list(PARTICLE_DTYPE.names)
    assert f"`point_step` is {PARTICLE_DTYPE.itemsize} bytes" in particles
    truth = text.split("### /plen/ground_truth")[1].split("###")[0]
    assert re.findall(r"`(\w+)`", truth) == list(TRUTH_DTYPE.names)


def test_message_fields_match_the_msg_files():
    text = section("Messages")
    for msg in ("FrameInfo", "Track", "TrackArray"):
        source = (REPO / "ros2_ws/src/plen_msgs/msg" / f"{msg}.msg").read_text()
        fields = [line.split()[1] for line in source.splitlines()
                  if line.strip() and not line.startswith("#") and "=" not in line.split("#")[0]]
        constants = re.findall(r"^uint8 (\w+)=", source, re.M)
        entry = text.split(f"- `{msg}`:")[1].split("\n- `")[0]
        for name in fields + constants:
            assert f"`{name}`" in entry, (msg, name)


def test_csv_columns_are_the_tools_columns():
    from plen_locate.ground_truth import GROUND_TRUTH_COLUMNS
    from plen_locate.locate_cli import CSV_COLUMNS
    from plen_track.tracks_io import PARTICLE_REQUIRED_COLUMNS, TRACK_COLUMNS

    files = section("Files users exchange")
    assert f"`{','.join(CSV_COLUMNS)}`" in files
    assert f"`{','.join(TRACK_COLUMNS)}`" in files
    assert f"`{','.join(PARTICLE_REQUIRED_COLUMNS)}`" in files
    base = [c for c in GROUND_TRUTH_COLUMNS if "_t" not in c]
    assert f"`{','.join(base)}`" in files
    per_type = [c.replace("_t0", "_tT") for c in GROUND_TRUTH_COLUMNS if c.endswith("_t0")]
    assert f"`{','.join(per_type)}`" in files
    assert len(GROUND_TRUTH_COLUMNS) == len(base) + 3 * len(per_type)


def test_calibration_keys_are_the_loaders_keys():
    from plen_locate.calibration import METRIC_KEYS, METRIC_OPTIONAL_KEYS, MICROLENS_KEYS, SENSOR_KEYS

    example = section("The calibration file (YAML)").split("```yaml")[1].split("```")[0]
    keys = re.findall(r"^\s*(\w+):", example, re.M) + re.findall(r"[{,]\s*(\w+):", example.splitlines()[1])
    assert set(keys) == ({"sensor", "microlens", "metric", "metric_report"} | set(SENSOR_KEYS) | set(MICROLENS_KEYS)
                         | set(METRIC_KEYS) | set(METRIC_OPTIONAL_KEYS))


@pytest.mark.parametrize("package", ["plen_driver", "plen_locate", "plen_track"])
def test_every_executable_is_listed_under_its_package(package):
    setup_py = (REPO / "ros2_ws/src" / package / "setup.py").read_text()
    declared = set(re.findall(r'"(\w+) = \w+[.\w]*:main"', setup_py))
    listed = set(re.findall(rf"^\| {package} \| `(\w+)` \|", section("Executables"), re.M))
    assert declared and listed == declared


def test_live_mode_keys_are_documented():
    from plen_driver.demo_report import LIVE_KEYS

    executables = section("Executables")
    summary = executables.split("**demo's `summary.yaml`.**")[1]
    missing = [key for key in LIVE_KEYS if f"`{key}`" not in summary]
    assert not missing, missing
    for key in ("skipped.behind", "bridged_frames", "late_skipped_notices", "max_waiting_frames"):
        assert f"`{key}`" in section("Topics"), key


def test_readme_links_the_interfaces_not_the_shared_design_file():
    readme = (REPO / "README.md").read_text()
    assert "(docs/interfaces.md)" in readme
    assert "DESIGN.md" not in readme
