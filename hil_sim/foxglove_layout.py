"""The Foxglove layout shipped as docs/foxglove_layout.json, built with foxglove-sdk's layout types (so it
is a layout Foxglove reads, field names and all): `python -m hil_sim.foxglove_layout [JOINTS] > FILE`.

Left, the 3D panel: the arm from /robot_description, moved by /tf, the obstacles and force arrows of
/scene, in the `world` frame. Right, three tabs: per joint, the residual against its contact and
collision thresholds with the true external joint torque beside it; the reflex state, strategy and
events over time with the contact force against its ISO/TS 15066 limits; the bus.
"""
from __future__ import annotations

import sys

from .scene3d import ROOT


def layout(n_joints: int = 7):
    import foxglove.layouts as fl
    view = fl.ThreeDeePanel(title="arm, obstacles and contact forces", config=fl.ThreeDeeConfig(
        fixed_frame=ROOT, follow_tf=ROOT, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(distance=2.6, perspective=True, phi=60.0, theta_offset=45.0,
                                            target=[0.0, 0.0, 0.5], target_offset=[0.0, 0.0, 0.0],
                                            target_orientation=[0.0, 0.0, 0.0, 1.0], fovy=45.0, near=0.01,
                                            far=50.0),
        topics={"/robot_description": fl.BaseRendererUrdfTopicSettings(visible=True, display_mode="visual",
                                                                       control_mode="transforms"),
                "/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))

    def residual_plot(j: int):
        k = j - 1
        return fl.SplitItem(proportion=1, content=fl.PlotPanel(title=f"joint {j}: residual vs thresholds",
                                                               config=fl.PlotConfig(show_legend=True, paths=[
            fl.PlotSeries(value=f"/firmware/residuals.r_Nm[{k}]", label="r (firmware)"),
            fl.PlotSeries(value=f"/sim/truth.tau_ext_Nm[{k}]", label="true external torque", line_style="dashed"),
            fl.PlotSeries(value=f"/firmware/residuals.contact_threshold_Nm[{k}]", label="contact threshold"),
            fl.PlotSeries(value=f"/firmware/residuals.collision_threshold_Nm[{k}]", label="collision threshold")],
            y_axis_label="Nm")))

    residuals = fl.SplitContainer(direction="column", items=[residual_plot(j) for j in range(1, n_joints + 1)])
    reaction = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=fl.StateTransitionsPanel(title="reflex state", config=fl.StateTransitionsConfig(
            show_points=True, paths=[
                fl.StateTransitionsSeries(value="/firmware/state.state", label="state"),
                fl.StateTransitionsSeries(value="/firmware/state.strategy", label="strategy"),
                fl.StateTransitionsSeries(value="/firmware/events.event", label="event")]))),
        fl.SplitItem(proportion=1, content=fl.PlotPanel(title="contact force vs ISO/TS 15066", config=fl.PlotConfig(
            show_legend=True, y_axis_label="N", paths=[
                fl.PlotSeries(value="/sim/truth.contacts[0].force_mag_N", label="true force (first contact)"),
                fl.PlotSeries(value="/sim/truth.contacts[0].limit_transient_N", label="transient limit"),
                fl.PlotSeries(value="/sim/truth.contacts[0].limit_quasi_static_N", label="quasi-static limit"),
                fl.PlotSeries(value="/firmware/contact.force_norm_N", label="identified force (firmware)",
                              show_line=False)])))])
    bus = fl.PlotPanel(title="bus load", config=fl.PlotConfig(show_legend=True, paths=[
        fl.PlotSeries(value="/bus/stats.load", label="mean load"),
        fl.PlotSeries(value="/bus/stats.load_peak", label="peak cycle")]))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=1, content=view),
        fl.SplitItem(proportion=1, content=fl.TabContainer(selected_tab_index=0, tabs=[
            fl.TabItem(title="residuals", content=residuals),
            fl.TabItem(title="reaction", content=reaction),
            fl.TabItem(title="bus", content=bus)]))]))


def layout_json(n_joints: int = 7) -> str:
    import json
    return json.dumps(json.loads(layout(n_joints).to_json()), indent=2, sort_keys=True)


if __name__ == "__main__":
    print(layout_json(int(sys.argv[1]) if len(sys.argv) > 1 else 7))
