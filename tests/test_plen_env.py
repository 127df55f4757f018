"""`./plen env` gives the environment a sourced ROS 2 install has (ros2 doctor and ros2cli read it).

`./plen run/test/demo` export the same variables: all go through the script's one `export_env`.
"""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROS_VARIABLES = ("ROS_DISTRO", "ROS_VERSION", "ROS_PYTHON_VERSION")


def plen_env_values(**preset: str) -> dict[str, str]:
    """The three variables after ``eval "$(./plen env)"`` in a shell that had ``preset`` set."""
    env = {k: v for k, v in os.environ.items() if k not in ROS_VARIABLES}
    env.update(preset)
    script = 'eval "$(./plen env 2>/dev/null)" && ' + " && ".join(f'echo "{v}=${{{v}-unset}}"' for v in ROS_VARIABLES)
    out = subprocess.run(["bash", "-c", script], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return dict(line.split("=", 1) for line in out.stdout.splitlines())


def test_plen_env_exports_the_ros_distribution_variables_unless_set():
    assert plen_env_values() == {"ROS_DISTRO": "kilted", "ROS_VERSION": "2", "ROS_PYTHON_VERSION": "3"}
    assert plen_env_values(ROS_DISTRO="rolling")["ROS_DISTRO"] == "rolling"

