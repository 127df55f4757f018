"""Every config/<node>.yaml holds exactly the parameters, and the defaults, its node declares."""
import importlib
from pathlib import Path

import pytest
import yaml

from generate_settings_files import NODES, config_yaml

SRC = Path(__file__).resolve().parents[1] / "ros2_ws" / "src"
CONFIGS = sorted(p for p in SRC.glob("*/config/*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: f"{p.parents[1].name}/{p.name}")
def test_config_matches_declared_parameters(path):
    package = path.parents[1].name
    document = yaml.safe_load(path.read_text())
    assert list(document) == [path.stem], f"{path}: top-level key must be the node name {path.stem}"
    parameters = document[path.stem]["ros__parameters"]
    module = importlib.import_module(f"{package}.{path.stem}")
    specs = {spec.name: spec for spec in module.PARAMS}
    assert set(parameters) == set(specs), f"{path}: differs from {module.__name__}.PARAMS"
    for name, value in parameters.items():
        default = specs[name].plain_default
        assert type(value) is type(default) or (isinstance(default, float) and isinstance(value, int)), name
        assert value == pytest.approx(default) if isinstance(default, float) else value == default, name


@pytest.mark.parametrize("package, node, comment", NODES, ids=[node for _, node, _ in NODES])
def test_config_file_is_the_generated_one(package, node, comment):
    path = SRC / package / "config" / f"{node}.yaml"
    assert path.read_text() == config_yaml(package, node, comment), \
        f"{path} is stale: run python tests/generate_settings_files.py --write"


def test_every_node_with_parameters_has_a_config_file():
    modules = [p for p in SRC.glob("*/*/*_node.py")]
    missing = [m.name for m in modules if not (m.parents[1] / "config" / f"{m.stem}.yaml").exists()]
    assert not missing, f"nodes without config/<node>.yaml: {missing}"
