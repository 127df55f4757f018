from glob import glob

from setuptools import find_packages, setup

package_name = "plen_driver"

# Each line is one executable: ros2 run plen_driver <name>
console_scripts = [
    "replay_node = plen_driver.replay_node:main",
    "record = plen_driver.record:main",
    "demo = plen_driver.demo:main",
    "frame_sink = plen_driver.frame_sink:main",
    "camera_node = plen_driver.camera_node:main",
    "monitor = plen_driver.monitor:main",
    "simulate = plen_driver.simulate:main",
    "sim_node = plen_driver.sim_node:main",
    "foxglove_bridge = plen_driver.foxglove_bridge:main",
]

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml") + glob("config/*.xml") + glob("config/*.json")),
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="plen developers",
    maintainer_email="plen@example.org",
    description="plen_driver",
    license="Apache-2.0",
    entry_points={"console_scripts": console_scripts},
)
