"""The synthetic R5 camera: raw frames, white images, dot targets, flows and recordings with exact truth.

numpy/scipy/opencv only (no rclpy). Modules: `render` (the camera: image formation), `truth`
(particles and the exact truth of a frame), `targets` (dot targets: poses, grids, simulated
detections), `flows` (particle motion with identity), `rxlive` (refocus-software outputs),
`recording` (files and bags).
"""
