"""Every package.xml declares what its package's Python code imports, and the packages stay layered.

The imports are read with `ast` from each ament_python package's modules and launch files
(lazy imports inside functions included, relative imports are the package's own). Third-party
import names map to rosdep keys; the few libraries without a rosdep key are pip-only and pinned
in requirements.txt instead.
"""
from __future__ import annotations

import ast
import sys
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "ros2_ws" / "src"
PYTHON_PACKAGES = ("plen_locate", "plen_driver", "plen_track")

#: import name -> rosdep key
ROSDEP_KEYS = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "cv2": "python3-opencv",
    "yaml": "python3-yaml",
    "matplotlib": "python3-matplotlib",
    "mpl_toolkits": "python3-matplotlib",  # matplotlib's own 3D axes
    "numba": "python3-numba",
    "tqdm": "python3-tqdm",
}
#: ROS packages imported under their own name
ROS_PACKAGES = {"rclpy", "sensor_msgs", "std_msgs", "geometry_msgs", "visualization_msgs", "diagnostic_msgs",
                "builtin_interfaces", "rcl_interfaces", "ament_index_python", "launch", "launch_ros", "plen_msgs",
                *PYTHON_PACKAGES}
#: message packages a package may declare without importing them (their types nest inside others)
MESSAGE_PACKAGES = {"std_msgs", "geometry_msgs", "builtin_interfaces"}
#: dependencies used without an import: package -> {key: why}
USED_WITHOUT_IMPORT = {"plen_locate": {"plen_msgs": "bags.py reads its .msg files from its share directory"}}
#: libraries without a rosdep key: import name -> requirements.txt name
PIP_ONLY = {"rosbags": "rosbags", "harvesters": "harvesters", "genicam": "genicam", "trackpy": "trackpy",
            "foxglove": "foxglove-sdk", "mcap": "mcap", "distributed": "distributed"}
#: which of our packages each one may use (the data path: locate <- track, locate/track <- driver)
ALLOWED_OURS = {"plen_locate": set(), "plen_track": {"plen_locate"}, "plen_driver": {"plen_locate", "plen_track"}}


def imported_names(package: str) -> dict[str, set[str]]:
    """Top-level names of every absolute import in the package, each with the files that import it."""
    root = SRC / package
    files = sorted((root / package).rglob("*.py")) + sorted((root / "launch").glob("*.py"))
    names: dict[str, set[str]] = {}
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                modules = [node.module]
            else:
                continue
            for module in modules:
                top = module.split(".")[0]
                if top not in sys.stdlib_module_names and top != "__future__":
                    names.setdefault(top, set()).add(str(path.relative_to(root)))
    return names


def declared_keys(package: str) -> set[str]:
    """The exec/run dependencies of a package.xml."""
    tree = ElementTree.parse(SRC / package / "package.xml")
    return {element.text.strip() for tag in ("exec_depend", "depend") for element in tree.getroot().iter(tag)}


def dependency_key(name: str) -> str | None:
    """The package.xml key of an import name; None for a pip-only library."""
    if name in PIP_ONLY:
        return None
    if name in ROSDEP_KEYS:
        return ROSDEP_KEYS[name]
    if name in ROS_PACKAGES:
        return name
    raise AssertionError(f"import {name!r} has no rosdep key in this test: add it to ROSDEP_KEYS or PIP_ONLY")


def requirement_names() -> set[str]:
    """Distribution names pinned in requirements.txt (lower case)."""
    lines = (line.split("#")[0].strip() for line in (ROOT / "requirements.txt").read_text().splitlines())
    return {line.split("==")[0].strip().lower() for line in lines if line}


@pytest.mark.parametrize("package", PYTHON_PACKAGES)
def test_package_xml_declares_every_import(package):
    """Each import has its key in package.xml, each declared key is used, pip-only ones are pinned."""
    imports = imported_names(package)
    declared = declared_keys(package)
    needed = {name: dependency_key(name) for name in imports if name != package}
    missing = {f"{key} ({', '.join(sorted(imports[name]))})" for name, key in needed.items()
               if key is not None and key not in declared}
    assert not missing, f"{package}/package.xml lacks: {sorted(missing)}"
    unused = (declared - {key for key in needed.values() if key is not None} - MESSAGE_PACKAGES
              - set(USED_WITHOUT_IMPORT.get(package, {})))
    assert not unused, f"{package}/package.xml declares what no module imports: {sorted(unused)}"
    unpinned = {PIP_ONLY[name] for name in needed if name in PIP_ONLY} - requirement_names()
    assert not unpinned, f"pip-only imports of {package} missing from requirements.txt: {sorted(unpinned)}"


@pytest.mark.parametrize("package", PYTHON_PACKAGES)
def test_packages_follow_the_data_path(package):
    """plen_locate uses none of ours, plen_track only plen_locate, plen_driver both."""
    ours = set(imported_names(package)) & set(PYTHON_PACKAGES) - {package}
    assert ours <= ALLOWED_OURS[package], f"{package} imports {sorted(ours - ALLOWED_OURS[package])}"


def test_unknown_import_is_reported():
    """An import missing from the tables fails with a message saying where to add it."""
    with pytest.raises(AssertionError, match="no rosdep key"):
        dependency_key("not_a_known_library")
    assert dependency_key("cv2") == "python3-opencv" and dependency_key("rosbags") is None
