"""The wire format of ``rmw_zenoh_cpp`` (ROS 2 Jazzy and later), from its ``docs/design.md``.

Everything a ROS 2 node on Zenoh puts on the network, and nothing else:

* data key expression ``<domain>/<fully qualified name without leading />/<DDS type>/<hash>``,
  e.g. ``0/robot1/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc9…``;
* payload: CDR, little endian, with its 4-byte encapsulation header (``rosbags`` writes it);
* attachment on every publication: sequence number (int64), source timestamp (int64 ns since
  the UNIX epoch), then the publisher's GID as one length byte (16) and 16 bytes, little endian;
* liveliness tokens ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/
  <namespace>/<node name>[/<topic>/<type>/<hash>/<qos>]`` with ``/`` in names written ``%``;
* the QoS field of a token: fields equal to ``rmw_zenoh_cpp``'s defaults (reliable,
  volatile, keep-last 42, infinite durations, automatic liveliness) are left empty.

Type hashes (REP 2011, ``RIHS01_`` + SHA-256 of the type description) are computed by
``rosbags`` from the message definitions of its ROS 2 Jazzy typestore; ``ackermann_msgs`` is
not in it, so its two definitions (``ros-drivers/ackermann_msgs``, branch ``ros2``) are
registered here.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, NamedTuple

from ..argtypes import int_in_range

__all__ = [
    "WireError", "ADMIN_SPACE", "MESSAGE_TYPES", "DEFAULT_TOPICS", "typestore", "dds_type_name", "type_hash",
    "topic_key", "domain_argument", "fully_qualified_name", "mangle", "Attachment", "encode_attachment",
    "decode_attachment", "Qos", "Token", "parse_token", "qos_field", "node_token", "endpoint_token", "make_gid",
    "prepare", "serialize", "deserialize",
]

#: The hermetic prefix of every ROS 2 liveliness token.
ADMIN_SPACE = "@ros2_lv"

#: Every message type this bench publishes or subscribes to (its graph and its bags).
MESSAGE_TYPES = (
    "nav_msgs/msg/Odometry",
    "sensor_msgs/msg/JointState",
    "ackermann_msgs/msg/AckermannDriveStamped",
    "geometry_msgs/msg/TwistStamped",
    "nav_msgs/msg/Path",
    "geometry_msgs/msg/PoseStamped",
    "std_msgs/msg/Float64MultiArray",
    "std_msgs/msg/String",
)

#: Topic names (relative: they resolve in the robot's namespace) the robot and the controller use.
DEFAULT_TOPICS = {
    "odom": "odom",                  # nav_msgs/msg/Odometry, robot → controller
    "joint_states": "joint_states",  # sensor_msgs/msg/JointState (φ), robot → controller
    "ackermann": "ackermann_cmd",    # ackermann_msgs/msg/AckermannDriveStamped, controller → robot
    "twist": "cmd_vel",              # geometry_msgs/msg/TwistStamped, controller → robot
}

# ackermann_msgs (ros-drivers/ackermann_msgs, ros2 branch), comments dropped: they are not
# part of the type description the hash is taken over.
_ACKERMANN_DEFINITIONS = {
    "ackermann_msgs/msg/AckermannDrive": (
        "float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
        "float32 acceleration\nfloat32 jerk\n"),
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nAckermannDrive drive\n",
}


class WireError(ValueError):
    """A payload, attachment, name or token that does not follow the rmw_zenoh wire format."""


@lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Jazzy typestore of ``rosbags``, with ``ackermann_msgs`` registered (built once)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict = {}
    for name, text in _ACKERMANN_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def _check_type(ros_type: str) -> tuple[str, str, str]:
    parts = ros_type.split("/")
    if len(parts) != 3 or parts[1] not in ("msg", "srv") or not all(parts):
        raise WireError(f"type: got {ros_type!r}, expected pkg/msg/Name")
    return parts[0], parts[1], parts[2]


def dds_type_name(ros_type: str) -> str:
    """``nav_msgs/msg/Odometry`` → ``nav_msgs::msg::dds_::Odometry_`` (the name CDR peers use)."""
    pkg, kind, name = _check_type(ros_type)
    return f"{pkg}::{kind}::dds_::{name}_"


@lru_cache(maxsize=None)
def type_hash(ros_type: str) -> str:
    """The RIHS01 type hash of a message type, e.g. ``RIHS01_df66…`` for ``std_msgs/msg/String``.

    Raises
    ------
    WireError
        For a type the typestore does not know.
    """
    _check_type(ros_type)
    store = typestore()
    if ros_type not in store.fielddefs:
        raise WireError(f"type: {ros_type!r} is not a known message type")
    return store.hash_rihs01(ros_type)


def fully_qualified_name(name: str, namespace: str = "/") -> str:
    """Resolve a topic name against a node namespace: ``odom`` in ``/robot1`` → ``/robot1/odom``.

    An absolute name (leading ``/``) is kept. Raises :class:`WireError` for an empty name,
    a ``~`` name or a namespace that is not absolute.
    """
    if not name or name.startswith("~"):
        raise WireError(f"topic: got {name!r}, expected a relative or absolute topic name")
    if not namespace.startswith("/"):
        raise WireError(f"namespace: got {namespace!r}, expected an absolute namespace like /robot1")
    if name.startswith("/"):
        fq = name
    else:
        fq = namespace.rstrip("/") + "/" + name
    if "//" in fq or fq.endswith("/") or any(c.isspace() for c in fq):
        raise WireError(f"topic: {fq!r} is not a valid ROS 2 name")
    return fq


#: ROS domain ids (ROS_DOMAIN_ID): 0..232 are the ones ROS 2 documents as safe on any platform.
MAX_DOMAIN = 232


#: argparse ``type=`` for a ROS domain id (``--ros2-domain``).
domain_argument = int_in_range(0, MAX_DOMAIN)


def topic_key(domain: int, topic: str, ros_type: str) -> str:
    """The data key expression of a topic: ``<domain>/<fq name without leading />/<DDS type>/<hash>``."""
    if not isinstance(domain, int) or domain < 0:
        raise WireError(f"domain: got {domain!r}, expected an integer >= 0")
    if not topic.startswith("/"):
        raise WireError(f"topic: got {topic!r}, expected a fully qualified name")
    return f"{domain}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def mangle(name: str) -> str:
    """A name as a single key chunk: every ``/`` becomes ``%`` (``/`` alone → ``%``)."""
    return name.replace("/", "%")


# -- attachment -------------------------------------------------------------------------------

_ATTACHMENT = struct.Struct("<qqB16s")
GID_SIZE = 16


class Attachment(NamedTuple):
    """The metadata ``rmw_zenoh_cpp`` attaches to every publication."""

    sequence_number: int
    source_timestamp: int     # ns since the UNIX epoch
    gid: bytes                # the publisher's 16-byte GID


def encode_attachment(sequence_number: int, source_timestamp: int, gid: bytes) -> bytes:
    """33 bytes: int64 seq, int64 timestamp (ns), length byte 16, 16 GID bytes (little endian)."""
    if len(gid) != GID_SIZE:
        raise WireError(f"gid: got {len(gid)} bytes, expected {GID_SIZE}")
    return _ATTACHMENT.pack(sequence_number, source_timestamp, GID_SIZE, bytes(gid))


def decode_attachment(data: bytes | bytearray | memoryview) -> Attachment:
    """Read an attachment; :class:`WireError` names what is wrong."""
    if len(data) != _ATTACHMENT.size:
        raise WireError(f"attachment: got {len(data)} bytes, expected {_ATTACHMENT.size}")
    seq, stamp, length, gid = _ATTACHMENT.unpack(bytes(data))
    if length != GID_SIZE:
        raise WireError(f"attachment: GID length byte is {length}, expected {GID_SIZE}")
    return Attachment(seq, stamp, gid)


def make_gid(token_key: str) -> bytes:
    """A 16-byte GID derived from an entity's liveliness key (unique per entity, stable).

    ``rmw_zenoh_cpp`` takes XXH3-128 of the same key; receivers only compare GIDs, so any
    stable digest of the key serves (BLAKE2b-128 here: in the standard library).
    """
    return hashlib.blake2b(token_key.encode(), digest_size=GID_SIZE).digest()


# -- QoS and liveliness tokens ----------------------------------------------------------------

# rmw's enum values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
_DEFAULT_DEPTH = 42     # rmw_zenoh_cpp's default depth (qos.cpp)


@dataclass(frozen=True)
class Qos:
    """The QoS an endpoint announces (deadline, lifespan, liveliness: rmw_zenoh's defaults).

    Parameters
    ----------
    reliability : int, default RELIABLE (1); BEST_EFFORT is 2
    durability : int, default VOLATILE (2); TRANSIENT_LOCAL is 1
    history : int, default KEEP_LAST (1); KEEP_ALL is 2
    depth : int, default 10 (rclcpp's default for a publisher or subscription)
    """

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10


def qos_field(qos: Qos) -> str:
    """The token's QoS chunk, as ``qos_to_keyexpr`` writes it: ``::,10:,:,:,,`` for the default.

    ``reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,s,ns``, each
    field left empty where it equals rmw_zenoh_cpp's default.
    """
    def field(value: int, default: int) -> str:
        return "" if value == default else str(value)

    return (f"{field(qos.reliability, RELIABLE)}:{field(qos.durability, VOLATILE)}:"
            f"{field(qos.history, KEEP_LAST)},{field(qos.depth, _DEFAULT_DEPTH)}:,:,:,,")


def _node_chunks(domain: int, zid: str, node_id: int, entity_id: int, kind: str, namespace: str,
                 node_name: str, enclave: str) -> str:
    if not node_name or "/" in node_name:
        raise WireError(f"node name: got {node_name!r}, expected a name without '/'")
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/{kind}/{mangle(enclave)}/"
            f"{mangle(namespace)}/{node_name}")


def node_token(domain: int, zid: str, node_id: int, namespace: str, node_name: str, *,
               enclave: str = "/") -> str:
    """``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<name>``."""
    return _node_chunks(domain, zid, node_id, node_id, "NN", namespace, node_name, enclave)


def endpoint_token(domain: int, zid: str, node_id: int, entity_id: int, kind: str, namespace: str,
                   node_name: str, topic: str, ros_type: str, qos: Qos, *, enclave: str = "/") -> str:
    """A publisher (``MP``) or subscription (``MS``) token: the node's chunks, then
    ``<mangled topic>/<DDS type>/<hash>/<qos>``."""
    if kind not in ("MP", "MS", "SS", "SC"):
        raise WireError(f"kind: got {kind!r}, expected MP, MS, SS or SC")
    return (_node_chunks(domain, zid, node_id, entity_id, kind, namespace, node_name, enclave)
            + f"/{mangle(topic)}/{dds_type_name(ros_type)}/{type_hash(ros_type)}/{qos_field(qos)}")


class Token(NamedTuple):
    """A liveliness token read back (names demangled; topic fields empty for a node)."""

    domain: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    enclave: str
    namespace: str
    node_name: str
    topic: str = ""
    dds_type: str = ""
    type_hash: str = ""
    qos: str = ""


def parse_token(key: str) -> Token:
    """Read a ``@ros2_lv/...`` key back into its fields; :class:`WireError` if it is not one."""
    parts = str(key).split("/")
    if len(parts) not in (9, 13) or parts[0] != ADMIN_SPACE or not all(parts):
        raise WireError(f"token: {key!r} is not an rmw_zenoh liveliness token (9 or 13 non-empty chunks)")
    if parts[5] not in ("NN", "MP", "MS", "SS", "SC"):
        raise WireError(f"token: entity kind {parts[5]!r} in {key!r}, expected NN, MP, MS, SS or SC")
    if (parts[5] == "NN") != (len(parts) == 9):
        raise WireError(f"token: {key!r}: a node token has 9 chunks, an endpoint token 13")
    try:
        domain = int(parts[1])
    except ValueError:
        raise WireError(f"token: domain {parts[1]!r} in {key!r} is not an integer") from None
    fields = [p.replace("%", "/") for p in parts[6:9]]
    rest = parts[9:]
    if rest:
        rest = [rest[0].replace("%", "/"), *rest[1:]]
    return Token(domain, parts[2], parts[3], parts[4], parts[5], *fields, *rest)


# -- CDR --------------------------------------------------------------------------------------

def prepare(ros_type: str) -> None:
    """Build the (de)serializers of a type now: ``rosbags`` generates them on first use, which
    takes tens of ms — too long for the first step of a 1 kHz loop."""
    typestore().get_msgdef(ros_type)


def serialize(message: Any, ros_type: str) -> bytes:
    """CDR bytes (little endian, with the encapsulation header) of a message."""
    return bytes(typestore().serialize_cdr(message, ros_type, little_endian=True))


def deserialize(payload: bytes | bytearray | memoryview, ros_type: str) -> Any:
    """A message from CDR bytes; :class:`WireError` for anything that is not one."""
    data = bytes(payload)
    if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
        raise WireError(f"{ros_type}: payload does not start with a CDR encapsulation header "
                        f"(got {data[:4].hex() or 'nothing'})")
    try:
        return typestore().deserialize_cdr(data, ros_type)
    except Exception as exc:   # rosbags raises struct.error, IndexError, UnicodeDecodeError, ...
        raise WireError(f"{ros_type}: malformed CDR payload of {len(data)} bytes: "
                        f"{type(exc).__name__}: {exc}") from None
