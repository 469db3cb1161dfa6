"""The Foxglove layout shipped as ``docs/foxglove/wmr-cosim-layout.json``, and the topics it names.

    python -m orchestration.live.layout [FILE]      # writes the layout (default: print it)

The layout is in the format the Foxglove app and Lichtblick export and import (``configById``
panel configurations, ``layout`` the tree of splits), and uses only the stream's channels
(``channels.RUN_TOPICS``), so it opens a live run (``--live``) and its recording (``run.mcap``:
everything but ``/wmr/status`` and ``/wmr/timing``, which are live only). Panels:

- **x–y path**: the robot (true pose) and the reference, a Plot of y against x, each series
  with its own x values;
- **position errors** e_x, e_y and **angle errors** e_θ, e_φ, and the **commands** v1, v2,
  over (simulated) time;
- **timing**: deadline misses so far and lateness (real time), round trip (lockstep);
- **status**: the run's ``/wmr/status`` message as it comes.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

__all__ = ["LAYOUT_PATH", "build", "to_json", "topics_named", "main"]

#: Where the layout is shipped.
LAYOUT_PATH = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "wmr-cosim-layout.json"

#: A message path's topic: from its leading ``/`` to the first ``.``, ``[`` or ``{`` (Foxglove's syntax).
_TOPIC = re.compile(r"^(/[^.\[{]+)")


def _series(value: str, label: str, *, x: str | None = None) -> dict:
    series = {"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label}
    if x is not None:
        series["xValuePath"] = x
    return series


def _plot(title: str, series: list[dict], **config) -> dict:
    return {"foxglovePanelTitle": title, "paths": series, "showXAxisLabels": True, "showYAxisLabels": True,
            "showLegend": True, "legendDisplay": "floating", "showPlotValuesInLegend": False, "isSynced": True,
            "xAxisVal": "timestamp", "sidebarDimension": 240, **config}


def _split(first, second, direction: str, percentage: float) -> dict:
    return {"first": first, "second": second, "direction": direction, "splitPercentage": percentage}


def build() -> dict:
    """The layout as a dict (:func:`to_json` is the shipped file's text)."""
    true_x, true_y = "/wmr/odom/true.pose.pose.position.x", "/wmr/odom/true.pose.pose.position.y"
    ref_x, ref_y = "/wmr/reference.pose.position.x", "/wmr/reference.pose.position.y"
    panels = {
        "Plot!path": _plot("x–y path: robot and reference",
                           [_series(true_y, "robot (true)", x=true_x), _series(ref_y, "reference", x=ref_x)],
                           xAxisVal="custom", xAxisPath={"value": true_x, "enabled": True}),
        "Plot!position_errors": _plot("position errors e_x, e_y (m)", [
            _series("/wmr/tracking_error.data[0]", "e_x"), _series("/wmr/tracking_error.data[1]", "e_y")]),
        "Plot!angle_errors": _plot("angle errors e_θ, e_φ (rad)", [
            _series("/wmr/tracking_error.data[2]", "e_θ"), _series("/wmr/tracking_error.data[3]", "e_φ")]),
        "Plot!commands": _plot("commands v1 (m/s), v2 (rad/s)", [
            _series("/wmr/command.drive.speed", "v1"), _series("/wmr/command.drive.steering_angle_velocity", "v2")]),
        "Plot!timing": _plot("deadline misses so far, lateness (µs), round trip (µs)", [
            _series("/wmr/timing.deadline_misses", "deadline misses"), _series("/wmr/timing.lateness_us", "lateness"),
            _series("/wmr/timing.rtt_us", "round trip")]),
        "RawMessages!status": {"foxglovePanelTitle": "run status", "topicPath": "/wmr/status", "diffEnabled": False,
                               "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False},
    }
    left = _split("Plot!path", "RawMessages!status", "column", 72)
    right = _split(_split("Plot!position_errors", "Plot!angle_errors", "column", 50),
                   _split("Plot!commands", "Plot!timing", "column", 50), "column", 50)
    return {"configById": panels, "globalVariables": {}, "userNodes": {}, "linkedGlobalVariables": [],
            "playbackConfig": {"speed": 1}, "layout": _split(left, right, "row", 50)}


def to_json(layout: dict) -> str:
    """The layout file's text (sorted keys, two-space indent, a final newline)."""
    return json.dumps(layout, indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def _message_paths(value) -> list[str]:
    """Every string in a panel configuration that is a message path (starts with ``/``)."""
    if isinstance(value, dict):
        return [path for item in value.values() for path in _message_paths(item)]
    if isinstance(value, list):
        return [path for item in value for path in _message_paths(item)]
    return [value] if isinstance(value, str) and value.startswith("/") else []


def topics_named(layout: dict) -> set[str]:
    """The topics a layout's panels read (the part of each message path before its fields)."""
    return {match.group(1) for path in _message_paths(layout["configById"]) if (match := _TOPIC.match(path))}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    text = to_json(build())
    if argv:
        Path(argv[0]).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
