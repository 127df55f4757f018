"""The launch description names real executables, installed config files and declared parameters.

`launch` is not on PyPI, so the file is checked statically: every Node(...) it builds must
start an executable the ament index resolves, load an installed config/<node>.yaml, and set
only parameters that node declares.
"""
import ast
import importlib
from pathlib import Path

from ament_index_python.packages import get_package_share_directory

from conftest import executable

LAUNCH = Path(__file__).resolve().parents[1] / "ros2_ws/src/plen_driver/launch/plen_graph.launch.py"


def nodes_in_launch_file():
    tree = ast.parse(LAUNCH.read_text())
    for call in ast.walk(tree):
        if isinstance(call, ast.Call) and getattr(call.func, "id", None) == "Node":
            kw = {k.arg: k.value for k in call.keywords}
            package, exe = kw["package"].value, kw["executable"].value
            params = kw["parameters"].elts
            config_call, overrides = params[0], params[1] if len(params) > 1 else ast.Dict(keys=[], values=[])
            yield package, exe, [a.value for a in config_call.args], [k.value for k in overrides.keys]


def test_launch_nodes_are_real():
    seen = set()
    for package, exe, config_args, override_keys in nodes_in_launch_file():
        executable(package, exe)
        assert config_args == [package, exe]
        assert (Path(get_package_share_directory(package)) / "config" / f"{exe}.yaml").is_file()
        declared = {spec.name for spec in importlib.import_module(f"{package}.{exe}").PARAMS}
        assert set(override_keys) <= declared, f"{exe}: {set(override_keys) - declared} not declared"
        seen.add(exe)
    assert {"replay_node", "camera_node", "etc_node", "tracker_node", "record"} <= seen
    assert "plen_graph.launch.py" in {p.name for p in
                                      (Path(get_package_share_directory("plen_driver")) / "launch").iterdir()}
