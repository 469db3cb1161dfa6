"""``--record mcap``: run.mcap read back with the ``mcap`` package and its ROS 2 decoder
(``mcap-ros2-support``: its own CDR reader, driven by the schemas in the file), not with the
``rosbags`` writer that wrote it, and checked against timeseries.csv.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from controller_service.ros2.messages import yaw_of
from controller_service.ros2.wire import type_hash
from wmr_cosim.cli import main as cosim
from orchestration.recorders.mcap import TOPICS, read_timeseries

ROOT = Path(__file__).resolve().parents[1]
H_NS = 1_000_000   # paper_c2: h = 1 ms


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    # case C2: a disturbance and measurement noise, so true and measured differ
    assert cosim(["run", str(ROOT / "scenarios" / "paper_c2.toml"), "--link", "inproc", "--out", str(out),
                  "--set", "simulation.duration=0.5", "--no-figures", "--record", "mcap"]) == 0
    columns, rows = read_timeseries(out / "timeseries.csv")
    with open(out / "run.mcap", "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        header, summary = reader.get_header(), reader.get_summary()
        decoded: dict[str, list] = {}
        for _schema, channel, message, ros_msg in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append((message.log_time, message.publish_time, ros_msg))
    return out, {c: i for i, c in enumerate(columns)}, rows, header, summary, decoded


def test_rosbag2_profile_types_and_counts(recorded):
    _out, _col, rows, header, summary, decoded = recorded
    assert header.profile == "ros2"
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == set(TOPICS)
    for topic, ros_type in TOPICS.items():
        channel = channels[topic]
        schema = summary.schemas[channel.schema_id]
        assert (schema.name, schema.encoding, channel.message_encoding) == (ros_type, "ros2msg", "cdr")
        expected = 1 if topic == "/wmr/metadata" else len(rows)
        assert summary.statistics.channel_message_counts[channel.id] == expected == len(decoded[topic])
    # the rosbag2 metadata record names every topic's type hash (what `ros2 bag info` shows)
    bag_metadata = summary.metadata_indexes
    assert any(index.name == "rosbag2" for index in bag_metadata)


def test_stamps_are_simulated_time(recorded):
    _out, _col, rows, _header, _summary, decoded = recorded
    for topic, messages in decoded.items():
        if topic == "/wmr/metadata":
            assert messages[0][0] == 0
            continue
        assert [m[0] for m in messages] == [k * H_NS for k in range(len(rows))]
        assert all(m[1] == m[0] for m in messages)
        if hasattr(messages[-1][2], "header"):
            stamp = messages[-1][2].header.stamp
            assert stamp.sec * 1_000_000_000 + stamp.nanosec == (len(rows) - 1) * H_NS


@pytest.mark.parametrize("which", [0, -1], ids=["first", "last"])
def test_values_match_the_csv(recorded, which):
    _out, col, rows, _header, _summary, decoded = recorded
    row = rows[which]

    def msg(topic):
        return decoded[topic][which][2]

    def c(name):
        return row[col[name]]

    true_pose = msg("/wmr/odom/true").pose.pose
    assert (true_pose.position.x, true_pose.position.y) == (c("x"), c("y"))
    assert yaw_of(true_pose.orientation) == pytest.approx(math.remainder(c("theta"), math.tau), abs=1e-12)
    assert msg("/wmr/odom/true").twist.twist.linear.x == c("v1")
    measured = msg("/wmr/odom/measured").pose.pose
    assert (measured.position.x, measured.position.y) == (c("x_meas"), c("y_meas"))
    assert (measured.position.x, measured.position.y) != (true_pose.position.x, true_pose.position.y)
    joints = msg("/wmr/joint_states")
    assert list(joints.name) == ["steering", "steering_measured"]
    assert list(joints.position) == [c("phi"), c("phi_meas")]
    drive = msg("/wmr/command").drive   # float32 on the wire
    assert drive.speed == pytest.approx(c("v1"), rel=1e-6, abs=1e-6)
    assert drive.steering_angle_velocity == pytest.approx(c("v2"), rel=1e-6, abs=1e-6)
    ref = msg("/wmr/reference").pose
    assert (ref.position.x, ref.position.y) == (c("x_d"), c("y_d"))
    assert yaw_of(ref.orientation) == pytest.approx(math.remainder(c("theta_d"), math.tau), abs=1e-12)
    errors = msg("/wmr/tracking_error")
    assert errors.layout.dim[0].label == "e_x,e_y,e_theta,e_phi"
    assert list(errors.data) == [c("e_x"), c("e_y"), c("e_theta"), c("e_phi")]
    assert list(msg("/wmr/disturbance").data) == [c("d1"), c("d2"), c("d3"), c("d4")]


def test_metadata_carries_metrics_and_scenario(recorded):
    out, _col, rows, _header, _summary, decoded = recorded
    document = json.loads(decoded["/wmr/metadata"][0][2].data)
    assert document["metrics"] == json.loads((out / "metrics.json").read_text())
    assert document["metrics"]["steps"] == len(rows)
    assert document["scenario"] == (out / "scenario.toml").read_text()


def test_schema_hashes_in_bag_metadata(recorded):
    out, *_ = recorded
    with open(out / "run.mcap", "rb") as handle:
        reader = make_reader(handle)
        records = {r.name: r.metadata for r in reader.iter_metadata()}
    text = records["rosbag2"]["serialized_metadata"]
    for ros_type in set(TOPICS.values()):
        assert type_hash(ros_type) in text


def test_sweep_keep_runs_records_each_run(tmp_path):
    sweep = tmp_path / "tiny.toml"
    sweep.write_text(f'name = "tiny"\nbase = "{ROOT / "scenarios" / "paper_c1.toml"}"\n'
                     '[[axis]]\nkey = "simulation.duration"\nvalues = [0.1]\n'
                     '[[axis]]\nkey = "controller.kind"\nvalues = ["hc", "fc"]\n')
    assert cosim(["sweep", str(sweep), "--out", str(tmp_path / "out"), "--workers", "1", "--keep-runs",
                  "--record", "mcap", "--quiet"]) == 0
    bags = sorted((tmp_path / "out" / "runs").glob("*/run.mcap"))
    assert len(bags) == 2
    for bag in bags:
        with open(bag, "rb") as handle:
            summary = make_reader(handle).get_summary()
        assert summary.statistics.message_count == 7 * 100 + 1


def test_sweep_record_needs_keep_runs(tmp_path, capsys):
    assert cosim(["sweep", str(ROOT / "scenarios" / "sweeps" / "noise_beyond.toml"), "--out", str(tmp_path),
                  "--record", "mcap"]) == 2
    assert "--record: got mcap without --keep-runs, expected --keep-runs" in capsys.readouterr().err
