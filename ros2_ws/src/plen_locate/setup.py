from glob import glob

from setuptools import find_packages, setup

package_name = "plen_locate"

# Each line is one executable: ros2 run plen_locate <name>
console_scripts = [
    "design = plen_locate.design:main",
    "calibrate_mla = plen_locate.calibrate_mla_cli:main",
    "locate = plen_locate.locate_cli:main",
    "etc_node = plen_locate.etc_node:main",
    "refocus_node = plen_locate.refocus_node:main",
    "calibrate_metric = plen_locate.calibrate_metric_cli:main",
    "recover = plen_locate.recover_cli:main",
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
    description="plen_locate",
    license="Apache-2.0",
    entry_points={"console_scripts": console_scripts},
)
