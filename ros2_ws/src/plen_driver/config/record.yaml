# Defaults of record, generated from its declared settings (tests/generate_settings_files.py);
# `ros2 param describe /record NAME` describes each.
record:
  ros__parameters:
    topics:
    - /plen/image_raw
    - /plen/particles
    - /plen/tracks
    output: ''
    storage: mcap
    max_segment_mb: 512.0
    max_segment_s: 0.0
    qos_depth: 100
