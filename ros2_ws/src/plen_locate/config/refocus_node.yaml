# Defaults of refocus_node, generated from its declared settings (tests/generate_settings_files.py);
# `ros2 param describe /refocus_node NAME` describes each.
# Radii in total-focus pixels, thresholds as fractions of full scale, times in s.
refocus_node:
  ros__parameters:
    calibration_file: ''
    output_topic: /plen/particles
    shard_index: 0
    shard_count: 1
    shard_period_s: 0.0
    qos_depth: 10
    expected_rate_hz: 0.0
    max_waiting_frames: 0
    wait_for_subscribers: 0
    focus_topic: /plen/refocus/focus
    depth_far_topic: /plen/refocus/depth_far
    depth_mid_topic: /plen/refocus/depth_mid
    depth_near_topic: /plen/refocus/depth_near
    lens_type_of_far_mid_near:
    - 0
    - 1
    - 2
    pairing_timeout_s: 2.0
    max_pending_sets: 16
    output_scale: 0.0
    bit_depth: 0
    background_half_width_px: 11
    noise_filter_px: 1.0
    noise_threshold: 0.0
    peak_threshold: 0.06
    peak_half_width_px: 8
    centroid_radius_px: 8.0
    centroid_refine_iterations: 1
    depth_radius_px: 8.0
    min_depth_samples: 8
    outlier_sigma: 2.0
    max_rejection_iterations: 20
    virtual_depth_min: 1.0
    virtual_depth_max: 100.0
