"""The files generated from the settings declarations: every config/<node>.yaml and the README's parameter reference.

Each setting is declared once, beside its config dataclass (`plen_locate.settings.setting`); after
adding or changing one, regenerate with

    eval "$(./plen env 2>/dev/null)"; python tests/generate_settings_files.py --write

`tests/test_config_files.py` and `tests/test_readme.py` fail while a shipped file differs.
"""
from __future__ import annotations

import importlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
SRC = ROOT / "ros2_ws" / "src"
HEADING = "## Parameter reference"

#: (package, node executable module, comment lines of its config/<node>.yaml)
NODES = [
    ("plen_driver", "replay_node", ""),
    ("plen_driver", "record", ""),
    ("plen_driver", "camera_node", ""),
    ("plen_driver", "sim_node", ""),
    ("plen_driver", "foxglove_bridge", ""),
    ("plen_locate", "etc_node", ""),
    ("plen_locate", "refocus_node", "Radii in total-focus pixels, thresholds as fractions of full scale, times in s."),
    ("plen_track", "tracker_node", "Tracker values from the thesis, Appendix C.2. Radii in mm, z_weight dimensionless "
                                   "(A_z), periods in s.\nScale the radii to your particle spacing and motion."),
]
#: (config dataclass, where it is set) of the settings that are no node's parameters
OFFLINE_CONFIGS = [
    ("plen_locate.refocus.config", "RawDepthConfig", "`locate --method refocus-raw --raw-depth-set NAME=VALUE`"),
    ("plen_locate.refocus.config", "CorrelationEtcConfig",
     "`locate --method etc-correlation --correlation-set NAME=VALUE` (ETC settings from `--set`)"),
    ("plen_track.multiframe", "MultiFrameConfig",
     "`track --name-with-dashes VALUE`; `process --passes`, the others the defaults"),
    ("plen_track.postprocess", "PostprocessConfig", "`track --name-with-dashes VALUE`; `process` uses the defaults"),
    ("plen_driver.synth.recording", "RecordingConfig",
     "`simulate` (options `--particles`, `--frames`, `--format`, `--npz`; the others named after the setting)"),
    ("plen_driver.demo", "DemoConfig", "`demo --name-with-dashes VALUE`"),
]


def node_params(package: str, node: str):
    """The declared parameters (`PARAMS`) of a node module."""
    return importlib.import_module(f"{package}.{node}").PARAMS


def config_yaml(package: str, node: str, comment: str) -> str:
    """The text of ``<package>/config/<node>.yaml``."""
    from plen_locate.settings import yaml_document

    header = (f"Defaults of {node}, generated from its declared settings (tests/generate_settings_files.py);\n"
              f"`ros2 param describe /{node} NAME` describes each." + (f"\n{comment}" if comment else ""))
    return yaml_document(node, node_params(package, node), header)


def readme_section() -> str:
    """The README's parameter reference."""
    from plen_locate.settings import markdown_table, settings_of

    lines = [HEADING, "",
             "Generated from the settings declarations (`python tests/generate_settings_files.py --write`; "
             "`tests/test_readme.py`",
             "checks that this section matches the code). Defaults are also in each package's `config/<node>.yaml`.",
             "The same rules hold for ROS parameters, YAML settings files and `--set NAME=VALUE`: bools are "
             "true/false,",
             "integers are whole numbers, floats take integers, NaN and infinities are refused, ranges are "
             "inclusive (`>0` exclusive).",
             ""]
    for package, node, _ in NODES:
        lines += [f"### {node} ({package})", "", markdown_table(node_params(package, node)), ""]
    for module, name, where in OFFLINE_CONFIGS:
        config_type = getattr(importlib.import_module(module), name)
        lines += [f"### {name} ({where})", "", markdown_table(settings_of(config_type)), ""]
    return "\n".join(lines)


def section_of(text: str) -> str:
    """The parameter reference as it stands in README text."""
    start = text.index(HEADING)
    end = text.find("\n## ", start + len(HEADING))
    return text[start:] if end < 0 else text[start:end + 1]


def expected_files() -> dict[Path, str]:
    """Every generated file and the text it should have."""
    files = {SRC / package / "config" / f"{node}.yaml": config_yaml(package, node, comment)
             for package, node, comment in NODES}
    text = README.read_text()
    section = readme_section() + "\n"
    files[README] = text.replace(section_of(text), section) if HEADING in text else \
        text.rstrip("\n") + "\n\n" + section
    return files


def main(argv: list[str]) -> int:
    """List the stale generated files (exit 1 if any), or rewrite them with ``--write``."""
    stale = [path for path, text in expected_files().items() if not path.exists() or path.read_text() != text]
    if "--write" in argv:
        for path, text in expected_files().items():
            if path in stale:
                path.write_text(text)
                print(f"wrote {path.relative_to(ROOT)}")
        return 0
    for path in stale:
        print(f"stale: {path.relative_to(ROOT)}")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
