# Defaults of record; every parameter is described by `ros2 param describe /record NAME`.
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
