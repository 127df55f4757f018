"""The README's parameter reference is the declared settings, exactly.

After changing a setting, rewrite the generated files with
    eval "$(./plen env 2>/dev/null)"; python tests/generate_settings_files.py --write
"""
from pathlib import Path

from generate_settings_files import HEADING, NODES, README, readme_section, section_of


def test_parameter_reference_matches_the_code():
    text = README.read_text()
    assert HEADING in text, "README lacks the parameter reference"
    assert section_of(text).strip() == readme_section().strip(), \
        "README parameter reference is stale: run python tests/generate_settings_files.py --write"


def test_every_node_executable_is_in_the_reference():
    executables = {p.stem for p in (Path(README).parent / "ros2_ws" / "src").glob("*/*/*_node.py")}
    assert executables <= {node for _, node, _ in NODES}, executables - {node for _, node, _ in NODES}
