"""The synthetic R5 camera: raw frames, white images, dot targets, flows and recordings with exact truth.

numpy/scipy/opencv only (no rclpy). Modules: `render` (image formation), `flows` (particle
motion with identity), `rxlive` (refocus-software outputs), `recording` (files and bags).
"""
