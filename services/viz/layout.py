"""The Foxglove layout of a rig: cameras, torque and angle plots, the planned leader trajectory, mode and
episode state. One layout for live (`biact viz`) and recorded data (an episode MCAP): the topics are the same.

    biact viz --rig omx --write-layout my_layout.json      # from what the live rig publishes
    services/viz/layouts/omx_sim.json                      # `biact up sim` (deploy/sim.toml), in the repo

The file is Foxglove's layout JSON (configById + the split tree), importable with Layouts > Import from file.
Panel configs are built with the foxglove-sdk's typed layout models (foxglove.layouts), so their keys are the
ones the app reads.

    +-------------------+--------------------------------+--------------------+
    | camera 1          | τ leader vs -τ follower, joint  | planned leader θ   |
    +-------------------+ (force feedback: they cancel)   | per joint (chunk)  |
    | camera 2 ...      +--------------------------------+--------------------+
    |                   | θ leader vs follower            | mode / episode     |
    +-------------------+--------------------------------+ log                |
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common import keys
from services.recorder.foxglove import episode_log_topic, joints_topic

from .bridge import chunk_topic, rig_topic

LAYOUT_DIR = Path(__file__).with_name("layouts")
SIM_LAYOUT = LAYOUT_DIR / "omx_sim.json"
# `biact up sim`: deploy/sim.toml's rig, its one pair and two cameras; the joints of sim/robots/omx.toml.
SIM_RIG = {
    "rig": "omx",
    "arms": {"main": ["j1", "j2", "j3", "j4", "gripper"]},
    "cameras": ["overhead", "gripper"],
}


def _panel(panel: Any) -> tuple[str, dict[str, Any]]:
    doc = json.loads(panel.to_json())
    return doc["panelType"], doc.get("config", {})


def _series(path: str, label: str) -> Any:
    import foxglove.layouts as fl

    return fl.PlotSeries(value=path, label=label, timestamp_method="receiveTime", enabled=True)


def _plot(series: list[Any], *, index: bool = False) -> Any:
    """A Plot of time series (the last 10 s, following live data), or of arrays against their index."""
    import foxglove.layouts as fl

    return fl.PlotPanel(config=fl.PlotConfig(
        paths=series,
        x_axis_val="index" if index else "timestamp",
        show_legend=True,
        legend_display="floating",
        following_view_width=None if index else 10.0,
    ))


def _split(direction: str, items: list[Any], first_share: float | None = None) -> Any:
    """A split tree with items side by side (row) or stacked (column), evenly unless first_share (%)."""
    if len(items) == 1:
        return items[0]
    share = first_share if first_share is not None else 100.0 / len(items)
    return {"first": items[0], "second": _split(direction, items[1:]), "direction": direction,
            "splitPercentage": share}


def build(rig: str, arms: dict[str, Sequence[str]], cameras: Sequence[str]) -> dict[str, Any]:
    """The layout document for a rig with these arms (joint names) and cameras."""
    import foxglove.layouts as fl

    panels: dict[str, dict[str, Any]] = {}

    def add(panel: Any, title: str) -> str:
        kind, config = _panel(panel)
        pid = f"{kind}!biact{len(panels):03d}"
        panels[pid] = {**config, "foxglovePanelTitle": title}
        return pid

    cam_ids = [add(fl.ImagePanel(config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        image_topic=keys.camera(rig, c)))), c) for c in cameras]
    torque, angle, chunk = [], [], []
    for arm, joints in arms.items():
        jt = joints_topic(rig, arm)
        # Force feedback at work: the leader's reaction torque mirrors the follower's (τ_l + τ_f -> 0).
        torque.append(add(_plot([s for j in joints for s in (
            _series(f"{jt}.leader.tau.{j}", f"τ_l {j}"), _series(f"{jt}.follower.tau.{j}", f"τ_f {j}"))]),
            f"{arm}: torque τ, leader and follower (N·m)"))
        angle.append(add(_plot([s for j in joints for s in (
            _series(f"{jt}.leader.pos.{j}", f"θ_l {j}"), _series(f"{jt}.follower.pos.{j}", f"θ_f {j}"))]),
            f"{arm}: angle θ, leader and follower (rad)"))
        ct = chunk_topic(rig, arm)
        chunk.append(add(_plot([_series(f"{ct}.pos.{j}[:]", f"θ̂_l {j}") for j in joints], index=True),
                         f"{arm}: planned leader θ, newest chunk (rad vs step)"))
    rt = rig_topic(rig)
    series = [fl.StateTransitionsSeries(value=f"{rt}.modes.{arm}", label=f"mode {arm}",
                                        timestamp_method="receiveTime") for arm in arms]
    series.append(fl.StateTransitionsSeries(value=f"{rt}.episode.recording", label="recording",
                                            timestamp_method="receiveTime"))
    modes = add(fl.StateTransitionsPanel(config=fl.StateTransitionsConfig(paths=series)),
                "mode and recording")
    state = add(fl.RawMessagesPanel(config=fl.RawMessagesConfig(topic_path=f"{rt}.episode")), "episode")
    events = add(fl.LogPanel(config=fl.LogConfig(topic_to_render=episode_log_topic(rig))), "episode events")
    columns = [
        *([_split("column", cam_ids)] if cam_ids else []),
        _split("column", [*torque, *angle]),
        _split("column", [*chunk, modes, state, events]),
    ]
    return {
        "configById": panels,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": _split("row", columns, 30.0 if cam_ids else None),
    }


def write(path: Path, rig: str, arms: dict[str, Sequence[str]], cameras: Sequence[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(build(rig, arms, cameras), indent=2, ensure_ascii=False) + "\n")
    return path


def sim_layout() -> dict[str, Any]:
    """What services/viz/layouts/omx_sim.json must hold (a test keeps the file equal to it)."""
    return build(SIM_RIG["rig"], SIM_RIG["arms"], SIM_RIG["cameras"])
