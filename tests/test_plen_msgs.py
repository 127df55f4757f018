"""plen_msgs: the messages build, cross a process boundary intact, and register in rosbags."""
import subprocess
import sys
import textwrap

from plen_locate.bags import typestore

PUBLISHER = textwrap.dedent("""
    import time, rclpy
    from rclpy.node import Node
    from plen_msgs.msg import Track, TrackArray
    from plen_locate.common.qos import data_qos
    rclpy.init()
    node = Node("track_publisher")
    pub = node.create_publisher(TrackArray, "/plen/tracks", data_qos(10))
    deadline = time.monotonic() + 20
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    msg = TrackArray(frame_index=41)
    msg.header.frame_id = "plen_camera_optical"
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
    for i in range(3):
        t = Track(id=1000 + i, n_frames=5 + i, first_stamp_ns=-7 + i, state=Track.STATE_PREDICTED)
        t.position.x, t.position.y, t.position.z = 0.001 * i, -0.002, 0.45
        t.velocity.x, t.acceleration.z = 0.01, -9.81
        msg.tracks.append(t)
    pub.publish(msg)
    pub.wait_for_all_acked(rclpy.duration.Duration(seconds=5))
    time.sleep(0.5)
    rclpy.shutdown()
""")


def test_track_array_between_two_processes(rclpy_context, ros_env):
    from rclpy.node import Node

    from conftest import spin_until
    from plen_locate.common.qos import data_qos
    from plen_msgs.msg import Track, TrackArray

    node = Node("track_listener", context=rclpy_context)
    got = []
    node.create_subscription(TrackArray, "/plen/tracks", got.append, data_qos(10))
    publisher = subprocess.Popen([sys.executable, "-c", PUBLISHER], env=ros_env)
    try:
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor(context=rclpy_context)
        executor.add_node(node)
        assert spin_until(node, lambda: got, 30, executor), "no TrackArray arrived"
    finally:
        publisher.wait(30)
    msg = got[0]
    assert msg.frame_index == 41 and msg.header.frame_id == "plen_camera_optical"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 345)
    assert [t.id for t in msg.tracks] == [1000, 1001, 1002]
    assert [t.n_frames for t in msg.tracks] == [5, 6, 7]
    assert msg.tracks[2].position.x == 0.002 and msg.tracks[0].acceleration.z == -9.81
    assert msg.tracks[1].first_stamp_ns == -6 and msg.tracks[0].state == Track.STATE_PREDICTED
    node.destroy_node()


def test_plen_msgs_register_in_the_rosbags_typestore():
    store = typestore()
    track_array = store.types["plen_msgs/msg/TrackArray"]
    track = store.types["plen_msgs/msg/Track"]
    point, vector = store.types["geometry_msgs/msg/Point"], store.types["geometry_msgs/msg/Vector3"]
    header = store.types["std_msgs/msg/Header"]
    stamp = store.types["builtin_interfaces/msg/Time"](sec=3, nanosec=4)
    msg = track_array(header=header(stamp=stamp, frame_id="f"), frame_index=2, tracks=[
        track(id=9, position=point(x=1.0, y=2.0, z=3.0), velocity=vector(x=0.0, y=0.0, z=0.0),
              acceleration=vector(x=0.0, y=0.0, z=1.0), n_frames=4, first_stamp_ns=5, state=1)])
    back = store.deserialize_cdr(store.serialize_cdr(msg, "plen_msgs/msg/TrackArray"), "plen_msgs/msg/TrackArray")
    assert back.tracks[0].id == 9 and back.tracks[0].position.z == 3.0 and back.frame_index == 2
