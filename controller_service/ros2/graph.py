"""A ROS 2 node on a Zenoh session: its liveliness tokens, publishers and subscriptions.

What ``rmw_zenoh_cpp`` does for a node, without ROS: the node and each endpoint declare a
liveliness token (so ``ros2 node list`` / ``ros2 topic info`` over Zenoh see them), a
publisher puts CDR with the attachment on the topic's key, a subscription reads it back.
The Zenoh session is the caller's (one per process, like a ROS 2 context); the node never
closes it.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from ..stats import ErrorLogLimiter
from .wire import (ADMIN_SPACE, Attachment, Qos, Token, WireError, parse_token, prepare, decode_attachment, deserialize, encode_attachment,
                   endpoint_token, fully_qualified_name, make_gid, node_token, serialize, topic_key)

__all__ = ["Ros2Node", "Ros2Publisher", "Ros2Subscription", "graph_tokens"]

log = logging.getLogger("controller_service.ros2")

# Node and entity ids are unique within a Zenoh session (a ROS 2 context); rmw_zenoh_cpp
# counts them per context too. One counter per process serves every session in it.
_ids = itertools.count()


class Ros2Publisher:
    """A ROS 2 publisher: CDR on the topic's key, with the rmw_zenoh attachment."""

    def __init__(self, node: "Ros2Node", topic: str, ros_type: str, qos: Qos) -> None:
        self.topic = topic
        self.ros_type = ros_type
        self.key = topic_key(node.domain, topic, ros_type)
        prepare(ros_type)
        self.token_key = node._endpoint_token("MP", topic, ros_type, qos)
        self.gid = make_gid(self.token_key)
        self.sequence_number = 0
        self._lock = threading.Lock()
        # KEEP_LAST: a slow subscriber makes this drop, never block (rmw_zenoh_cpp does the same)
        self._publisher = node.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.DROP,
                                                         express=True)
        self._token = node.session.liveliness().declare_token(self.token_key)
        self.closed = False

    def publish(self, message: Any) -> None:
        """Serialize and put one message (thread-safe)."""
        self.put(serialize(message, self.ros_type))

    def put(self, payload: bytes) -> None:
        """Put CDR bytes already serialized, with a fresh attachment."""
        with self._lock:
            if self.closed:
                return
            self.sequence_number += 1
            attachment = encode_attachment(self.sequence_number, time.time_ns(), self.gid)
            self._publisher.put(payload, attachment=attachment)

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            for entity in (self._token, self._publisher):
                try:
                    entity.undeclare()
                except zenoh.ZError:
                    pass   # the session closed first: already gone


class Ros2Subscription:
    """A ROS 2 subscription: each sample is decoded and handed to ``callback``.

    ``callback(message, attachment, arrival_ns)`` runs on the subscriber's handler thread;
    ``attachment`` is None when the publisher sent none (counted in ``missing_attachments``).
    A payload that is not a CDR message of the type is logged (rate-limited), counted in
    ``malformed`` and dropped; it never reaches the callback and never ends the subscription.
    """

    def __init__(self, node: "Ros2Node", topic: str, ros_type: str, callback: Callable[[Any, Attachment | None, int], None],
                 qos: Qos) -> None:
        self.topic = topic
        self.ros_type = ros_type
        self.key = topic_key(node.domain, topic, ros_type)
        prepare(ros_type)
        self.token_key = node._endpoint_token("MS", topic, ros_type, qos)
        self.callback = callback
        self.received = 0
        self.malformed = 0
        self.missing_attachments = 0
        self._limiter = ErrorLogLimiter()
        self._subscriber = node.session.declare_subscriber(self.key, self._on_sample)
        self._token = node.session.liveliness().declare_token(self.token_key)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        arrival = time.perf_counter_ns()
        try:
            message = deserialize(sample.payload.to_bytes(), self.ros_type)
        except WireError as exc:
            self.malformed += 1
            if self._limiter.should_log():
                log.warning("%s: dropped a malformed message (#%d): %s", self.topic, self.malformed, exc)
            return
        attachment = None
        if sample.attachment is not None:
            try:
                attachment = decode_attachment(sample.attachment.to_bytes())
            except WireError as exc:
                if self._limiter.should_log():
                    log.warning("%s: %s", self.topic, exc)
        if attachment is None:
            self.missing_attachments += 1
        self.received += 1
        try:
            self.callback(message, attachment, arrival)
        except Exception:   # a callback must not die: log and keep receiving
            log.exception("%s: subscription callback failed", self.topic)

    def close(self) -> None:
        for entity in (self._token, self._subscriber):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass


class Ros2Node:
    """A ROS 2 node on an open Zenoh session.

    Parameters
    ----------
    session : zenoh.Session
        The process's Zenoh session (not closed by the node).
    name : str
        Node name (no ``/``).
    namespace : str, default "/"
        Absolute node namespace, e.g. ``/robot1``; relative topic names resolve in it.
    domain : int, default 0
        ROS domain id (``ROS_DOMAIN_ID``).
    enclave : str, default "/"
        SROS enclave (``/`` when security is off).
    """

    def __init__(self, session: zenoh.Session, name: str, *, namespace: str = "/", domain: int = 0,
                 enclave: str = "/") -> None:
        fully_qualified_name("n", namespace)   # validates the namespace
        self.session = session
        self.name = name
        self.namespace = namespace
        self.domain = int(domain)
        self.enclave = enclave
        self.zid = str(session.info.zid())
        self.node_id = next(_ids)
        self.token_key = node_token(self.domain, self.zid, self.node_id, namespace, name, enclave=enclave)
        self._token = session.liveliness().declare_token(self.token_key)
        self._entities: list[Ros2Publisher | Ros2Subscription] = []

    def _endpoint_token(self, kind: str, topic: str, ros_type: str, qos: Qos) -> str:
        return endpoint_token(self.domain, self.zid, self.node_id, next(_ids), kind, self.namespace, self.name,
                              topic, ros_type, qos, enclave=self.enclave)

    def resolve(self, topic: str) -> str:
        """The fully qualified name of ``topic`` in this node's namespace."""
        return fully_qualified_name(topic, self.namespace)

    def create_publisher(self, topic: str, ros_type: str, *, qos: Qos = Qos()) -> Ros2Publisher:
        """A publisher on ``topic`` (resolved in the node's namespace)."""
        publisher = Ros2Publisher(self, self.resolve(topic), ros_type, qos)
        self._entities.append(publisher)
        return publisher

    def create_subscription(self, topic: str, ros_type: str, callback: Callable[[Any, Attachment | None, int], None],
                            *, qos: Qos = Qos()) -> Ros2Subscription:
        """A subscription on ``topic`` (resolved in the node's namespace)."""
        subscription = Ros2Subscription(self, self.resolve(topic), ros_type, callback, qos)
        self._entities.append(subscription)
        return subscription

    def close(self) -> None:
        """Undeclare every endpoint, then the node's token; idempotent."""
        entities, self._entities = self._entities, []
        for entity in entities:
            entity.close()
        if self._token is not None:
            try:
                self._token.undeclare()
            except zenoh.ZError:
                pass
            self._token = None

    def __enter__(self) -> "Ros2Node":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()


def graph_tokens(session: zenoh.Session, domain: int = 0, *, timeout: float = 1.0) -> list[Token]:
    """The ROS 2 graph of a domain as its liveliness tokens (what ``ros2 node list`` reads).

    Keys under ``@ros2_lv/<domain>`` that are not valid tokens are skipped.
    """
    tokens = []
    for reply in session.liveliness().get(f"{ADMIN_SPACE}/{int(domain)}/**", timeout=timeout):
        if reply.ok is None:
            continue
        try:
            tokens.append(parse_token(str(reply.ok.key_expr)))
        except WireError:
            pass
    return tokens
