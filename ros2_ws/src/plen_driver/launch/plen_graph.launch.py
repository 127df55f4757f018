"""The live plen graph for a full ROS 2 install: source -> etc_node x N -> tracker_node (+ recorder).

    ros2 launch plen_driver plen_graph.launch.py source:=/data/run42 calibration:=camera.yaml \
        white:=white.png shards:=2 record:=/data/run42_results

``source`` is a bag or image directory for replay_node, or ``camera`` for camera_node (then
``cti_path``). A camera, or a replay at ``rate`` > 0, does not wait for the graph: the locators
then take the newest frame of their shard and skip (count, announce) older ones when they fall
behind (etc_node ``max_waiting_frames`` 1), so latency stays bounded. ``topic_prefix:=/cam2``
moves every topic of the graph from /plen to /cam2 (ROS remapping, `plen_locate.topics.remappings`),
so a second camera's graph can run beside the first.
Every node reads its defaults from its package's config/<node>.yaml, the same
files the nodes declare; the arguments here override a few of them.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from plen_locate import topics


def config(package: str, node: str) -> str:
    """The installed config/<node>.yaml of ``package``."""
    return os.path.join(get_package_share_directory(package), "config", f"{node}.yaml")


def graph(context):
    """The graph's nodes for the launch arguments."""
    arg = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    shards = int(arg("shards"))
    remap = topics.remappings(arg("topic_prefix"))
    live = arg("source") == "camera" or float(arg("rate")) > 0
    recorders = 1 if arg("record") else 0  # a subscriber the first frames and clouds must reach too
    fastdds = os.path.join(get_package_share_directory("plen_driver"), "config", "fastdds_large_frames.xml")
    env = {"FASTDDS_DEFAULT_PROFILES_FILE": os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE", fastdds)}
    actions = []
    if arg("source") == "camera":
        actions.append(Node(package="plen_driver", executable="camera_node", name="camera_node",
                            parameters=[config("plen_driver", "camera_node"), {"cti_path": arg("cti_path")}],
                            remappings=remap, additional_env=env))
    else:
        actions.append(Node(package="plen_driver", executable="replay_node", name="replay_node",
                            parameters=[config("plen_driver", "replay_node"),
                                        {"source": arg("source"), "rate": float(arg("rate")),
                                         "wait_for_subscribers": shards + recorders, "shutdown_when_done": False}],
                            remappings=remap, additional_env=env))
    for index in range(shards):
        actions.append(Node(package="plen_locate", executable="etc_node", name=f"etc_node_{index}",
                            parameters=[config("plen_locate", "etc_node"),
                                        {"calibration_file": arg("calibration"), "white_images": arg("white"),
                                         "shard_index": index, "shard_count": shards,
                                         "max_waiting_frames": 1 if live else 0,
                                         "wait_for_subscribers": 1 + recorders}],  # the tracker (+ the recorder)
                            remappings=remap, additional_env=env))
    actions.append(Node(package="plen_track", executable="tracker_node", name="tracker_node",
                        parameters=[config("plen_track", "tracker_node")], remappings=remap, additional_env=env))
    if arg("record"):
        actions.append(Node(package="plen_driver", executable="record", name="record",
                            parameters=[config("plen_driver", "record"), {"output": arg("record")}],
                            remappings=remap, additional_env=env))
    return actions


def generate_launch_description():
    """The launch arguments and the graph built from them."""
    return LaunchDescription([
        DeclareLaunchArgument("source", description="bag or image directory to replay, or 'camera'"),
        DeclareLaunchArgument("calibration", description="calibration file (YAML)"),
        DeclareLaunchArgument("white", description="white image of the micro-lens array"),
        DeclareLaunchArgument("shards", default_value="1", description="etc_node processes sharing the frames"),
        DeclareLaunchArgument("rate", default_value="1.0", description="replay speed (0 = as fast as possible)"),
        DeclareLaunchArgument("cti_path", default_value="", description="GenTL producer for source:=camera"),
        DeclareLaunchArgument("record", default_value="", description="recording directory (empty = none)"),
        DeclareLaunchArgument("topic_prefix", default_value=topics.PREFIX,
                              description="namespace of the graph's topics (e.g. /cam2 for a second camera)"),
        OpaqueFunction(function=graph),
    ])
