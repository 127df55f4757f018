"""The README's parameter reference is the nodes' declared parameters, exactly.

After changing a node's PARAMS, rewrite the section with
    eval "$(./plen env 2>/dev/null)"; python tests/test_readme.py --write
"""
import importlib
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"
NODES = [("plen_driver", "replay_node"), ("plen_driver", "record"), ("plen_driver", "camera_node"),
         ("plen_driver", "sim_node"), ("plen_locate", "etc_node"), ("plen_locate", "refocus_node"),
         ("plen_track", "tracker_node")]
HEADING = "## Parameter reference"


def generated_section() -> str:
    from plen_locate.common.params import markdown_table

    lines = [HEADING, "",
             "Generated from each node's `PARAMS` (`plen_locate.common.params.markdown_table`); `tests/test_readme.py`",
             "checks that this section matches the code. Defaults are also in each package's `config/<node>.yaml`.",
             ""]
    for package, node in NODES:
        params = importlib.import_module(f"{package}.{node}").PARAMS
        lines += [f"### {node} ({package})", "", markdown_table(params), ""]
    return "\n".join(lines)


def readme_section(text: str) -> str:
    start = text.index(HEADING)
    end = text.find("\n## ", start + len(HEADING))
    return text[start:] if end < 0 else text[start:end + 1]


def test_parameter_reference_matches_the_code():
    text = README.read_text()
    assert HEADING in text, "README lacks the parameter reference"
    assert readme_section(text).strip() == generated_section().strip(), \
        "README parameter reference is stale: run python tests/test_readme.py --write"


def test_every_node_executable_is_in_the_reference():
    executables = {p.stem for p in (README.parent / "ros2_ws" / "src").glob("*/*/*_node.py")}
    assert executables <= {node for _, node in NODES}, executables - {node for _, node in NODES}


if __name__ == "__main__" and "--write" in sys.argv:
    text = README.read_text()
    section = generated_section() + "\n"
    text = text.replace(readme_section(text), section) if HEADING in text else text.rstrip("\n") + "\n\n" + section
    README.write_text(text)
