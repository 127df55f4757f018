"""The numeric cores, CLIs and offline tools import no rclpy (they run on machines without ROS)."""
import pkgutil
from pathlib import Path

from conftest import run_python_without_rclpy

SRC = Path(__file__).resolve().parents[1] / "ros2_ws" / "src"
# modules that are ROS nodes or ROS glue by design
ROS_MODULES = {"record", "frame_sink", "monitor", "demo", "qos", "diagnostics", "node_main", "params", "rcl_serialized",
               "foxglove_bridge"}


def core_modules() -> list[str]:
    names = []
    for package in ("plen_locate", "plen_driver", "plen_track"):
        for info in pkgutil.walk_packages([str(SRC / package / package)], prefix=f"{package}."):
            leaf = info.name.rsplit(".", 1)[-1]
            if leaf.endswith("_node") or leaf in ROS_MODULES or leaf.startswith("_"):
                continue
            names.append(info.name)
    return sorted(names)


def test_core_modules_import_with_rclpy_unavailable():
    modules = core_modules()
    assert {"plen_locate.camera", "plen_track.tracker", "plen_locate.sources"} <= set(modules)
    code = "import importlib\n" + "".join(f"importlib.import_module({m!r})\n" for m in modules)
    result = run_python_without_rclpy(code)
    assert result.returncode == 0, result.stderr[-3000:]


def test_the_check_would_catch_an_rclpy_import():
    result = run_python_without_rclpy("import plen_driver.record")
    assert result.returncode != 0 and "rclpy" in result.stderr
