from glob import glob

from setuptools import find_packages, setup

package_name = "plen_track"

# Each line is one executable: ros2 run plen_track <name>
console_scripts = [
    "process = plen_track.process_cli:main",
    "track = plen_track.track_cli:main",
    "tracker_node = plen_track.tracker_node:main",
]

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="plen developers",
    maintainer_email="plen@example.org",
    description="plen_track",
    license="Apache-2.0",
    entry_points={"console_scripts": console_scripts},
)
