# Defaults of tracker_node, generated from its declared settings (tests/generate_settings_files.py);
# `ros2 param describe /tracker_node NAME` describes each.
# Tracker values from the thesis, Appendix C.2. Radii in mm, z_weight dimensionless (A_z), periods in s.
# Scale the radii to your particle spacing and motion.
tracker_node:
  ros__parameters:
    search_radius_mm: 1.2
    neighbourhood_radius_mm: 3.0
    trust_radius_mm: 0.3
    prediction_radius_mm: 1.0
    z_weight: 0.05
    fit_points_max: 10
    fit_order: 2
    min_frames_for_prediction: 4
    max_prediction_frames: 3
    min_neighbour_matches: 1
    continue_failed_predictions: true
    prediction_points: 5
    prediction_radius_residuals: 4.0
    predict_tentative: true
    field_neighbours: 8
    field_min_neighbours: 3
    field_radius_spacings: 2.5
    field_max_radius_mm: 0.8
    cold_search_spacings: 1.2
    cold_min_matches: 3
    max_candidates: 8
    max_neighbours: 8
    growth_rounds: 2
    warn_displacement_spacings: 1.0
    frame_period_s: 0.0
    reorder_depth_frames: 4
    reorder_max_wait_s: 0.5
    segment_jump_s: 5.0
    marker_period_s: 0.2
    marker_history_frames: 20
    marker_speed_max_m_per_s: 0.05
    marker_line_width_m: 0.0002
    qos_depth: 100
