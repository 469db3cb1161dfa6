"""``run.mcap``: a finished run as a rosbag2 MCAP file of standard ROS 2 messages.

Written with ``rosbags``' rosbag2 writer (MCAP storage: ``ros2msg`` schemas with RIHS01
hashes, CDR messages), so Foxglove, PlotJuggler and ``ros2 bag info run.mcap`` open it. Every
message is stamped with simulated time t_k = k·h (header stamp, log and publish time, in ns
from the integer step index). Topics, one message per step unless said otherwise:

=============================  ==========================================  ==========================
topic                          type                                        content
=============================  ==========================================  ==========================
``/wmr/odom/true``             nav_msgs/msg/Odometry                       x, y, θ (true); twist v1
``/wmr/odom/measured``         nav_msgs/msg/Odometry                       x̂, ŷ, θ̂ (what the law saw)
``/wmr/joint_states``          sensor_msgs/msg/JointState                  steering: φ true, φ measured
``/wmr/command``               ackermann_msgs/msg/AckermannDriveStamped    v1, v2 as the ROS 2 command
``/wmr/reference``             geometry_msgs/msg/PoseStamped               x_d, y_d, θ_d
``/wmr/tracking_error``        std_msgs/msg/Float64MultiArray              e_x, e_y, e_θ, e_φ
``/wmr/disturbance``           std_msgs/msg/Float64MultiArray              d1 … d4
``/wmr/metadata``              std_msgs/msg/String                         once, at t = 0: JSON of
                                                                           metrics.json + scenario
=============================  ==========================================  ==========================
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from controller_service.ros2 import messages as m
from controller_service.ros2.wire import serialize, typestore

__all__ = ["TOPICS", "StepMessages", "write_run_mcap", "read_timeseries"]

#: topic → message type, in the order they are declared in the file.
TOPICS = {
    "/wmr/odom/true": "nav_msgs/msg/Odometry",
    "/wmr/odom/measured": "nav_msgs/msg/Odometry",
    "/wmr/joint_states": "sensor_msgs/msg/JointState",
    "/wmr/command": "ackermann_msgs/msg/AckermannDriveStamped",
    "/wmr/reference": "geometry_msgs/msg/PoseStamped",
    "/wmr/tracking_error": "std_msgs/msg/Float64MultiArray",
    "/wmr/disturbance": "std_msgs/msg/Float64MultiArray",
    "/wmr/metadata": "std_msgs/msg/String",
}
ERROR_LABELS = "e_x,e_y,e_theta,e_phi"
DISTURBANCE_LABELS = "d1,d2,d3,d4"


class StepMessages:
    """The messages of one step (every topic but ``/wmr/metadata``) from a row of the run's columns.

    One definition of what each topic carries, for the bag (:func:`write_run_mcap`) and the
    live stream (``orchestration.live``).

    Parameters
    ----------
    columns : sequence of str
        The row's column names (those of ``timeseries.csv``).
    step : float
        The step h in s (the command's steering angle φ + v2·h).
    """

    def __init__(self, columns: Sequence[str], step: float) -> None:
        it = {name: i for i, name in enumerate(columns)}.__getitem__
        self.h = step
        self._pose = it("x"), it("y"), it("theta"), it("phi")
        self._measured = it("x_meas"), it("y_meas"), it("theta_meas"), it("phi_meas")
        self._reference = it("x_d"), it("y_d"), it("theta_d")
        self._v = it("v1"), it("v2")
        self._errors = [it(n) for n in ("e_x", "e_y", "e_theta", "e_phi")]
        self._disturbances = [it(n) for n in ("d1", "d2", "d3", "d4")]

    def __call__(self, t_ns: int, row: Sequence[float]) -> tuple[tuple[str, Any], ...]:
        """``(topic, message)`` of every per-step topic, in the order of :data:`TOPICS`, stamped ``t_ns``."""
        (ix, iy, ith, iphi), (jx, jy, jth, jphi) = self._pose, self._measured
        dx, dy, dth = self._reference
        v1, v2 = float(row[self._v[0]]), float(row[self._v[1]])
        return (
            ("/wmr/odom/true", m.odometry(t_ns, row[ix], row[iy], row[ith], v=v1)),
            ("/wmr/odom/measured", m.odometry(t_ns, row[jx], row[jy], row[jth])),
            ("/wmr/joint_states", m.joint_state(t_ns, ["steering", "steering_measured"], [row[iphi], row[jphi]])),
            ("/wmr/command", m.ackermann_command(t_ns, v1, v2, float(row[jphi]), self.h)),
            ("/wmr/reference", m.pose_stamped(t_ns, row[dx], row[dy], row[dth])),
            ("/wmr/tracking_error", m.float64_array([row[i] for i in self._errors], ERROR_LABELS)),
            ("/wmr/disturbance", m.float64_array([row[i] for i in self._disturbances], DISTURBANCE_LABELS)),
        )


def read_timeseries(path: str | Path) -> tuple[tuple[str, ...], list[tuple[float, ...]]]:
    """(columns, rows of floats) of a run's timeseries.csv."""
    with open(path, newline="", encoding="utf-8") as handle:
        reader = csv.reader(handle)
        columns = tuple(next(reader))
        rows = [tuple(map(float, row)) for row in reader]
    return columns, rows


def write_run_mcap(out_dir: str | Path, *, columns: Sequence[str] | None = None, rows: Any = None,
                   step: float | None = None, metadata: dict | None = None, path: str | Path | None = None) -> Path:
    """Write ``run.mcap`` of a finished run; returns its path.

    Parameters
    ----------
    out_dir : path
        The run's directory (its ``timeseries.csv``, ``scenario.toml`` and ``metrics.json``
        are read for whatever is not given).
    columns, rows : optional
        The run's column names and rows (``RunResult.columns`` and ``RunResult.series``, or
        any sequence of rows); default: read ``timeseries.csv``.
    step : float, optional
        The step h in s; default: ``simulation.step`` of ``scenario.toml``.
    metadata : dict, optional
        What goes on ``/wmr/metadata``; default: ``{"metrics": metrics.json, "scenario": scenario.toml}``.
    path : path, optional
        Where to write; default ``out_dir/run.mcap`` (replaced if it exists).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    out_dir = Path(out_dir)
    if columns is None or rows is None:
        columns, rows = read_timeseries(out_dir / "timeseries.csv")
    scenario_text = (out_dir / "scenario.toml").read_text(encoding="utf-8") if (out_dir / "scenario.toml").exists() else ""
    if step is None:
        step = float(tomllib.loads(scenario_text)["simulation"]["step"])
    if metadata is None:
        metrics_path = out_dir / "metrics.json"
        metrics = json.loads(metrics_path.read_text(encoding="utf-8")) if metrics_path.exists() else None
        metadata = {"metrics": metrics, "scenario": scenario_text}
    target = Path(path) if path is not None else out_dir / "run.mcap"
    period_ns = round(step * 1e9)

    # rosbags writes a rosbag2 directory <dir>/<dir>.mcap + metadata.yaml; the .mcap alone is
    # a complete file (schemas, channels, statistics), so it is moved out and the rest dropped.
    with tempfile.TemporaryDirectory(dir=out_dir, prefix=".mcap-") as tmp:
        bag = Path(tmp) / "run"
        store = typestore()
        writer = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        conns = {topic: writer.add_connection(topic, ros_type, typestore=store) for topic, ros_type in TOPICS.items()}
        writer.write(conns["/wmr/metadata"], 0, serialize(m.string(json.dumps(metadata, sort_keys=True)),
                                                            "std_msgs/msg/String"))
        messages = StepMessages(columns, step)
        for k, row in enumerate(rows):
            t = k * period_ns   # simulated time from the step index, never a float sum
            for topic, msg in messages(t, row):
                writer.write(conns[topic], t, serialize(msg, TOPICS[topic]))
        writer.close()
        partial = target.with_name(target.name + ".part")
        shutil.move(str(bag / "run.mcap"), partial)
        os.replace(partial, target)
    return target
