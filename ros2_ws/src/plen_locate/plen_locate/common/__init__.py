"""ROS glue shared by every plen node: message <-> numpy conversions, QoS, stamps, diagnostics.

These modules import ROS message packages (and `qos`, `diagnostics`, `node_main` import rclpy);
the numeric cores elsewhere in plen_locate and plen_track never import them.
"""
