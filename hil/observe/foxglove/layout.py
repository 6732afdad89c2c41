"""The Foxglove layout for a run's decoded channels (docs/foxglove_layout.json is made from it).

    python -m hil.observe.foxglove.layout > docs/foxglove_layout.json

Left: the 3D scene in the ``enu`` display frame, following the AUV. Right, top to bottom: the
optical link (bit rate and length, with an up/down indicator), the tracking (the fix's
relative position and the thrust), the latest acoustic buffer (four hydrophones against
sample index), and tabs with the event log and the raw fix. ``docs/viewing.md`` explains it.
The panels are built with foxglove-sdk's layout types and written in the app's export format.
"""

from __future__ import annotations

import json
from typing import Any

import foxglove.layouts as fl

from hil.observe.foxglove.channels import (
    CH_AUV_POSE,
    CH_BUFFER,
    CH_EVENTS,
    CH_FIX,
    CH_FIX_POSE,
    CH_LINK,
    CH_SCENE,
    CH_SHIP_POSE,
    CH_THRUST,
)
from hil.observe.foxglove.scene import FRAME_AUV, FRAME_DISPLAY


def _series(path: str, label: str, color: str) -> fl.PlotSeries:
    return fl.PlotSeries(value=path, label=label, color=color, enabled=True)


def _scene_panel() -> fl.ThreeDeePanel:
    topics: dict[str, fl.BaseRendererTopicSettings] = {
        CH_SCENE.topic: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        CH_SHIP_POSE.topic: fl.BaseRendererPoseTopicSettings(visible=True, type="axis"),
        CH_AUV_POSE.topic: fl.BaseRendererPoseTopicSettings(visible=True, type="axis"),
        CH_FIX_POSE.topic: fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color="#ff5a1f"
        ),
    }
    return fl.ThreeDeePanel(
        title="scene: ship, AUV, cone, optical line, hydrophones, fix",
        config=fl.ThreeDeeConfig(
            follow_tf=FRAME_AUV,
            fixed_frame=FRAME_DISPLAY,
            topics=topics,
            camera_state=fl.ThreeDeeCameraState(distance=25.0, perspective=True, phi=60.0),
        ),
    )


def _link_panels() -> fl.SplitContainer:
    plot = fl.PlotPanel(
        title="optical link",
        config=fl.PlotConfig(
            paths=[
                _series(f"{CH_LINK.topic}.bitrate_mbps", "bit rate (Mbit/s)", "#2ca02c"),
                _series(f"{CH_LINK.topic}.d_m", "link length d (m)", "#1f77b4"),
                _series(f"{CH_LINK.topic}.psi_deg", "pointing error ψ (deg)", "#9467bd"),
            ],
            show_legend=True,
        ),
    )
    indicator = fl.IndicatorPanel(
        title="link",
        config=fl.IndicatorConfig(
            path=f"{CH_LINK.topic}.link_up",
            style="background",
            rules=[fl.IndicatorRule(raw_value="1", operator="=", color="#2ca02c", label="UP")],
            fallback_color="#d62728",
            fallback_label="DOWN",
        ),
    )
    return fl.SplitContainer(
        direction="row",
        items=[fl.SplitItem(proportion=4, content=plot), fl.SplitItem(content=indicator)],
    )


def _tracking_panel() -> fl.PlotPanel:
    return fl.PlotPanel(
        title="tracking: fix (body frame) and thrust",
        config=fl.PlotConfig(
            paths=[
                _series(f"{CH_FIX.topic}.e_x_m", "fix e_x (m)", "#d62728"),
                _series(f"{CH_FIX.topic}.e_y_m", "fix e_y (m)", "#ff7f0e"),
                _series(f"{CH_FIX.topic}.sigma_major_m", "fix 1σ major (m)", "#8c564b"),
                _series(f"{CH_THRUST.topic}.tau_surge_n", "τ surge (N)", "#17becf"),
                _series(f"{CH_THRUST.topic}.tau_yaw_nm", "τ yaw (N m)", "#bcbd22"),
            ],
            show_legend=True,
        ),
    )


def _buffer_panel() -> fl.PlotPanel:
    colors = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728")
    return fl.PlotPanel(
        title="acoustic buffer (latest window, 4 hydrophones)",
        config=fl.PlotConfig(
            paths=[
                _series(f"{CH_BUFFER.topic}.h{i + 1}[:]", f"hydrophone {i + 1}", colors[i])
                for i in range(4)
            ],
            x_axis_val="index",
            show_legend=True,
        ),
    )


def _tabs() -> fl.TabContainer:
    log = fl.LogPanel(
        title="events: faults, services, link, watchdog",
        config=fl.LogConfig(topic_to_render=CH_EVENTS.topic, show_name=True),
    )
    raw = fl.RawMessagesPanel(title="fix", config=fl.RawMessagesConfig(topic_path=CH_FIX.topic))
    return fl.TabContainer(
        tabs=[fl.TabItem(title="events", content=log), fl.TabItem(title="fix", content=raw)]
    )


def layout() -> fl.Layout:
    """The layout described in the module docstring."""
    right = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=_link_panels()),
            fl.SplitItem(content=_tracking_panel()),
            fl.SplitItem(content=_buffer_panel()),
            fl.SplitItem(content=_tabs()),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=_scene_panel()),
                fl.SplitItem(proportion=2, content=right),
            ],
        )
    )


_APP_PANEL_TYPE = {"ThreeDee": "3D"}  # the SDK's names -> the app's panel ids


def app_layout() -> dict[str, Any]:
    """:func:`layout` in the Foxglove app's export format (``configById`` + mosaic tree),
    which the app's Layouts -> Import from file reads."""
    config_by_id: dict[str, Any] = {}
    counts: dict[str, int] = {}

    def panel_id(kind: str) -> str:
        counts[kind] = counts.get(kind, 0) + 1
        return f"{kind}!hil{counts[kind]}"

    def node(c: dict[str, Any]) -> Any:
        if c["type"] == "panel":
            pid = panel_id(_APP_PANEL_TYPE.get(c["panelType"], c["panelType"]))
            config_by_id[pid] = dict(c.get("config") or {})
            if c.get("title"):
                config_by_id[pid]["foxglovePanelTitle"] = c["title"]
            return pid
        if c["type"] == "tabs":
            pid = panel_id("Tab")
            tabs = [{"title": t["title"], "layout": node(t["content"])} for t in c["tabs"]]
            config_by_id[pid] = {"activeTabIdx": c.get("selectedTabIndex", 0), "tabs": tabs}
            return pid
        return split(c["direction"], c["items"])

    def split(direction: str, items: list[dict[str, Any]]) -> Any:
        # A mosaic node splits in two: n items become a right-leaning chain of halves.
        if len(items) == 1:
            return node(items[0]["content"])
        first, rest = items[0], items[1:]
        total = first["proportion"] + sum(i["proportion"] for i in rest)
        return {
            "first": node(first["content"]),
            "second": split(direction, rest),
            "direction": direction,
            "splitPercentage": round(100.0 * first["proportion"] / total, 1),
        }

    mosaic = node(json.loads(layout().to_json())["content"])
    return {
        "configById": config_by_id,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": mosaic,
    }


def layout_json() -> str:
    """The layout as the indented JSON of docs/foxglove_layout.json (the app's format)."""
    return json.dumps(app_layout(), indent=2, ensure_ascii=False) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
