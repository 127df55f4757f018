# Defaults of foxglove_bridge, generated from its declared settings (tests/generate_settings_files.py);
# `ros2 param describe /foxglove_bridge NAME` describes each.
foxglove_bridge:
  ros__parameters:
    host: 127.0.0.1
    port: 8765
    max_rate_hz: 5.0
    preview_downsample: 4
    calibration_file: ''
    trail_frames: 20
    max_tracks_drawn: 2000
    speed_max_m_per_s: 0.0
    line_width_px: 2.0
    mark_diameter_px: 6.0
