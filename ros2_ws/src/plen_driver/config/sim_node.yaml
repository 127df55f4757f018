# Defaults of sim_node, generated from its declared settings (tests/generate_settings_files.py);
# `ros2 param describe /sim_node NAME` describes each.
sim_node:
  ros__parameters:
    preset: macro_f2.4
    flow: vortex_ring
    particles: 1000
    fps: 5.0
    frames: 0
    seed: 0
    frame_id: plen_camera_optical
    bit_depth: 8
    image_topic: /plen/image_raw
    truth_topic: /plen/ground_truth
    qos_depth: 10
    wait_for_subscribers: 0
    shutdown_when_done: true
