# Defaults of replay_node, generated from its declared settings (tests/generate_settings_files.py);
# `ros2 param describe /replay_node NAME` describes each.
replay_node:
  ros__parameters:
    source: ''
    bag_topic: /plen/image_raw
    topic: /plen/image_raw
    frame_id: ''
    fps: 10.0
    rate: 1.0
    repeat: 1
    stamps: auto
    start_offset_s: 0.0
    wait_for_subscribers: 1
    qos_depth: 20
    shutdown_when_done: true
    flow_control_topic: ''
    max_in_flight: 4
    flow_control_timeout_s: 10.0
    mode: frames
    refocus_topic_prefix: /plen/refocus
    refocus_byte_order: little
