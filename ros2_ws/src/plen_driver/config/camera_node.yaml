# Defaults of camera_node, generated from its declared settings (tests/generate_settings_files.py);
# `ros2 param describe /camera_node NAME` describes each.
camera_node:
  ros__parameters:
    cti_path: ''
    serial_number: ''
    exposure_us: 0.0
    frame_rate_hz: 0.0
    pixel_format: Mono8
    frame_id: plen_camera_optical
    topic: /plen/image_raw
    fetch_timeout_s: 1.0
    reconnect_interval_s: 1.0
    qos_depth: 20
