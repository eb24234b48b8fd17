"""The Foxglove layout for an exported session (``docs/foxglove-layout.json``): the 3D
scene in the stage frame, the force plot, the probe table, the log and the left
microphone. Built with the Foxglove SDK's layout types, so it is the format the app
imports (*Layouts → Import from file*)."""

from __future__ import annotations


def session_layout() -> str:
    """The layout as JSON text."""
    import foxglove.layouts as fl

    scene = fl.ThreeDeePanel(
        title="Stage",
        config=fl.ThreeDeeConfig(
            follow_tf="stage",
            follow_mode="follow-none",
            topics={
                "/stage/cloud": fl.BaseRendererPointCloudTopicSettings(
                    visible=True, point_size=2.0, point_shape="square", color_mode="rgba-fields"
                ),
                "/scene/probes": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/scene/plan": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            },
            camera_state=fl.ThreeDeeCameraState(
                distance=0.35, perspective=True, phi=50.0, target=(0.1, 0.1, 0.0)
            ),
        ),
    )
    force = fl.PlotPanel(
        title="Force during each probe",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value="/probe/force.force_n", label="force (N)", enabled=True),
                fl.PlotSeries(
                    value="/probe/force.displacement_mm", label="displacement (mm)", enabled=True
                ),
            ],
            show_legend=True,
        ),
    )
    table = fl.TablePanel(title="Probes", config=fl.TableConfig(topic_path="/probe/result"))
    log = fl.LogPanel(title="Jobs", config=fl.LogConfig(topic_to_render="/log"))
    audio = fl.AudioPanel(title="Left microphone", config=fl.AudioConfig(topic="/audio/left"))
    side = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(proportion=2, content=force),
            fl.SplitItem(proportion=2, content=table),
            fl.SplitItem(proportion=1, content=log),
            fl.SplitItem(proportion=1, content=audio),
        ],
    )
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=scene),
                fl.SplitItem(proportion=2, content=side),
            ],
        )
    )
    return layout.to_json()


if __name__ == "__main__":
    import json

    print(json.dumps(json.loads(session_layout()), indent=2))
