"""What the live stream carries: its channels, their schemas, and the messages of one state.

A run's stream has the ``--record mcap`` topics with the same names and message types
(``orchestration.recorders.mcap.TOPICS``: ROS 2 messages, CDR, ``ros2msg`` schemas), so one
Foxglove layout serves a live run and its recording, plus two JSON channels of its own:

=================  ==================================================================
``/wmr/status``    the run: status (``running`` until its end), step, t, progress,
                   scenario, controller, mode, link, message
``/wmr/timing``    per state: deadline misses so far, lateness, command age, stale
                   commands so far (real time), round trip (lockstep), states dropped
                   by the stream so far; a figure the mode has not is left out
=================  ==================================================================

A sweep's stream has ``/wmr/sweep/progress`` (runs done, failed, total) and
``/wmr/sweep/run`` (each finished run's record, as in results.jsonl).
"""

from __future__ import annotations

import math
from functools import lru_cache

from ..recorders.json_file import json_text
from ..recorders.mcap import TOPICS as MCAP_TOPICS

__all__ = ["SUBPROTOCOL", "STATUS_TOPIC", "TIMING_TOPIC", "METADATA_TOPIC", "RUN_TOPICS", "SWEEP_TOPICS",
           "JSON_TOPICS", "JSON_SCHEMAS", "ros2msg_schema", "json_document", "timing_document"]

#: The WebSocket subprotocol the server speaks: the Foxglove WebSocket protocol
#: (``foxglove.websocket.v1``) under the name foxglove-sdk servers accept.
SUBPROTOCOL = "foxglove.sdk.v1"

STATUS_TOPIC, TIMING_TOPIC, METADATA_TOPIC = "/wmr/status", "/wmr/timing", "/wmr/metadata"
SWEEP_PROGRESS_TOPIC, SWEEP_RUN_TOPIC = "/wmr/sweep/progress", "/wmr/sweep/run"

#: JSON topic → its JSON schema (advertised with the channel; ``title`` is the schema name).
JSON_SCHEMAS: dict[str, dict] = {
    STATUS_TOPIC: {
        "title": "wmr_cosim.RunStatus", "type": "object",
        "properties": {"status": {"type": "string"}, "message": {"type": "string"},
                       "step": {"type": "integer"}, "steps": {"type": "integer"}, "t": {"type": "number"},
                       "progress": {"type": "number"}, "scenario": {"type": "string"},
                       "controller": {"type": "string"}, "mode": {"type": "string"}, "link": {"type": "string"}},
    },
    TIMING_TOPIC: {
        "title": "wmr_cosim.Timing", "type": "object",
        "properties": {"t": {"type": "number"}, "deadline_misses": {"type": "integer"},
                       "stale_commands": {"type": "integer"}, "lateness_us": {"type": "number"},
                       "cmd_age_us": {"type": "number"}, "rtt_us": {"type": "number"},
                       "stream_dropped": {"type": "integer"}},
        # one type per field: Foxglove's JSON-schema reader takes no ["number", "null"]; a figure
        # the mode does not have is left out
        "required": ["t", "deadline_misses", "stale_commands", "stream_dropped"],
    },
    SWEEP_PROGRESS_TOPIC: {
        "title": "wmr_cosim.SweepProgress", "type": "object",
        "properties": {"done": {"type": "integer"}, "failed": {"type": "integer"}, "total": {"type": "integer"},
                       "progress": {"type": "number"}},
    },
    SWEEP_RUN_TOPIC: {"title": "wmr_cosim.SweepRun", "type": "object",
                      "properties": {"run_id": {"type": "string"}, "status": {"type": "string"}}},
}

#: A run's channels, topic → message type (a JSON schema's title for the JSON ones), in advertising order.
RUN_TOPICS: dict[str, str] = {**MCAP_TOPICS, STATUS_TOPIC: JSON_SCHEMAS[STATUS_TOPIC]["title"],
                              TIMING_TOPIC: JSON_SCHEMAS[TIMING_TOPIC]["title"]}
#: A sweep's channels.
SWEEP_TOPICS: dict[str, str] = {topic: JSON_SCHEMAS[topic]["title"] for topic in (SWEEP_PROGRESS_TOPIC, SWEEP_RUN_TOPIC)}
#: The channels encoded as JSON; every other one is CDR.
JSON_TOPICS = frozenset(JSON_SCHEMAS)


@lru_cache(maxsize=None)
def ros2msg_schema(ros_type: str) -> str:
    """The ``ros2msg`` schema text of a type: its definition, then each type it uses after a
    ``====`` line and ``MSG: pkg/Name`` (what rosbag2's MCAP files and Foxglove's decoders read)."""
    from controller_service.ros2.wire import typestore

    text, _md5 = typestore().generate_msgdef(ros_type, ros_version=2)
    return text


def json_document(document: dict) -> bytes:
    """A JSON channel's payload (strict JSON, as metrics.json: NaN and infinities as null)."""
    return json_text(document, separators=(",", ":")).encode("utf-8")


def timing_document(t: float, deadline_misses: int, stale_commands: int, lateness_us: float, cmd_age_us: float,
                    rtt_us: float, dropped: int) -> dict:
    """One ``/wmr/timing`` message; a figure that is NaN (the mode has none) is left out."""
    document = {"t": t, "deadline_misses": deadline_misses, "stale_commands": stale_commands, "stream_dropped": dropped}
    for name, value in (("lateness_us", lateness_us), ("cmd_age_us", cmd_age_us), ("rtt_us", rtt_us)):
        if math.isfinite(value):
            document[name] = value
    return document
