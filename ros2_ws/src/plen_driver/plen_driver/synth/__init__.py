"""The synthetic R5 camera: raw frames, white images, dot targets, flows and recordings with exact truth.

numpy/scipy/opencv only (no rclpy). Modules: `render` (the camera: image formation), `psf`
(point-spread models and vignetting shapes), `family` (seeded draws of whole cameras with their true
calibration), `whites` (white images of family cameras), `truth` (particles and the exact truth of a
frame), `targets` (dot targets: poses, grids, simulated detections), `flows` (particle motion with
identity), `rxlive` (refocus-software outputs), `recording` (files and bags).
"""
