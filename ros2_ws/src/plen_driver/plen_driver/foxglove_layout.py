"""The Foxglove layout of the bridge's topics, written to ``config/foxglove_layout.json``.

3D view (particles, track lines) beside the preview with its particle marks, the node status
lines and the level changes below. After changing the bridge's topics, rewrite the file with
``python -m plen_driver.foxglove_layout > ros2_ws/src/plen_driver/config/foxglove_layout.json``
(tests/test_foxglove_bridge.py checks that it matches).
"""
from __future__ import annotations

import json

import foxglove.layouts as fl

from plen_driver.live_view import BODY_FRAME, VIEW_TOPICS


def layout() -> fl.Layout:
    """The layout: a 3D panel, the preview image, the diagnostics lines and the log."""
    three_d = fl.ThreeDeePanel(title="particles and tracks", config=fl.ThreeDeeConfig(
        follow_tf=BODY_FRAME,
        topics={VIEW_TOPICS["particles"]: fl.BaseRendererPointCloudTopicSettings(
                    visible=True, point_size=4.0, color_mode="colormap", color_field="z", color_map="turbo"),
                VIEW_TOPICS["tracks"]: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    image = fl.ImagePanel(title="preview", config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        image_topic=VIEW_TOPICS["preview"],
        annotations={VIEW_TOPICS["marks"]: fl.ImageAnnotationSettings(visible=True)})))
    status = fl.RawMessagesPanel(title="node status", config=fl.RawMessagesConfig(
        topic_path=f"{VIEW_TOPICS['diagnostics']}.nodes[:].line", expansion="all"))
    log = fl.LogPanel(title="level changes", config=fl.LogConfig(topic_to_render=VIEW_TOPICS["log"]))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=image), fl.SplitItem(proportion=1, content=status),
        fl.SplitItem(proportion=1, content=log)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=right)]))


def layout_json() -> str:
    """The layout as the indented JSON of the shipped file."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
