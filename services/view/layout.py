"""The Foxglove layout for covfleet (deploy/foxglove/covfleet-layout.json), built with
foxglove-sdk's layout types so it stays in step with the app's panel configuration:

    +-------------------------+------------------+
    | 3D: top view of floor   | Image: camera +  |
    | (/floor, /tf, robots)   | markers          |
    |                         +------------------+
    |                         | Plot: H_a, H_r   |
    +-------------------------+------------------+
    | Table: robots (reason, held, x, y, target distance) |
    +------------------------------------------------------+

`python -m services.view.layout > deploy/foxglove/covfleet-layout.json` rewrites the file
(tests/test_view.py checks that the file matches)."""
from __future__ import annotations

import json

import foxglove.layouts as fl

from services.view import scene


def layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(title="Floor (top view)", config=fl.ThreeDeeConfig(
        follow_tf=scene.FLOOR, fixed_frame=scene.FLOOR, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=4.0, phi=0.0, theta_offset=0.0,
                                            target=(0.0, 0.0, 0.0), target_offset=(0.0, 0.0, 0.0)),
        topics={scene.FLOOR_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True, show_outlines=True)}))
    image = fl.ImagePanel(title="Camera", config=fl.ImageConfig(
        topics={scene.FLOOR_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},  # the cells on the image
        image_mode=fl.ImageModeConfig(
        image_topic=scene.IMAGE_TOPIC, calibration_topic=scene.CALIBRATION_TOPIC,
        annotations={scene.MARKERS_TOPIC: fl.ImageAnnotationSettings(visible=True)})))
    plot = fl.PlotPanel(title="Coverage", config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f"{scene.COVERAGE_TOPIC}.Ha", label="H_a (%)", enabled=True, color="#1f77b4",
                             timestamp_method="receiveTime"),
               fl.PlotSeries(value=f"{scene.COVERAGE_TOPIC}.Hr", label="H_r (%)", enabled=True, color="#d62728",
                             line_style="dashed", timestamp_method="receiveTime")],
        show_legend=True, min_y_value=0, max_y_value=100, x_axis_val="timestamp", y_axis_label="%"))
    table = fl.TablePanel(title="Robots", config=fl.TableConfig(topic_path=f"{scene.COVERAGE_TOPIC}.robots"))
    right = fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=0.55, content=image),
                                                         fl.SplitItem(proportion=0.45, content=plot)])
    top = fl.SplitContainer(direction="row", items=[fl.SplitItem(proportion=0.6, content=three_d),
                                                    fl.SplitItem(proportion=0.4, content=right)])
    return fl.Layout(content=fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=0.78, content=top), fl.SplitItem(proportion=0.22, content=table)]))


def layout_json() -> str:
    """The layout as the file holds it: indented JSON."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
