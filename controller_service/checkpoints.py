"""Checkpoint records and resume proofs: what both ends of a session need to move it (docs/protocol.md §5.6, §4.7).

An instance of a pool sends the client of a session a **checkpoint record** on the session's
``ckpt`` key every ``checkpoint_every`` steps (and one in the open and resume replies): sealed
with the session's key like every record (§5.4), its plaintext is a 24-byte header the client
reads (which measurement the law had stepped last, the checkpoint's number) followed by the
**checkpoint** proper, an opaque blob that only the pool can make and open (sealed with the
operator's pool key, ``controller_service.pool``).

To move the session to another instance the client sends ``resume`` with that blob and a
**proof**: the measurements it sent since the checkpoint, sealed with the session's key for
that instance's control key and that blob. The proof shows the client holds the session id
without sending it, binds the request to one instance and one checkpoint, and carries the
replay. Both sides build it with the functions here; nothing here needs the pool key.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import struct
from collections.abc import Iterable, Sequence
from typing import NamedTuple

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from .protocol import (CHECKPOINT, COMMAND_SIZE, MEASUREMENT_SIZE, NONCE_SIZE, PROTOCOL_VERSION, SEAL_OVERHEAD,
                       ProtocolError, SealError, session_key)

__all__ = ["CheckpointHeader", "CHECKPOINT_HEADER_SIZE", "FLAG_NO_MEASUREMENT", "RESUME_LABEL",
           "encode_checkpoint_record", "decode_checkpoint_record", "resume_aad", "seal_proof", "open_proof",
           "replay_digest", "b64encode", "b64decode"]

#: Checkpoint header flag: the law had stepped no measurement yet (the checkpoint of an open).
FLAG_NO_MEASUREMENT = 0x0001
# version u8, kind u8 (3), flags u16, seq u32, k i64, number u64
_HEADER = struct.Struct("<BBHIqQ")
CHECKPOINT_HEADER_SIZE = _HEADER.size   # 24
#: The associated data of a proof starts with these bytes (docs/protocol.md §4.7).
RESUME_LABEL = b"wmr-ctl-v4 resume"


class CheckpointHeader(NamedTuple):
    """What a checkpoint record tells its client.

    Attributes
    ----------
    seq, k : int
        seq and k of the last measurement the law stepped before the checkpoint (meaningless
        with :data:`FLAG_NO_MEASUREMENT`; k is then −1).
    number : int
        The checkpoint's number in its session: 1 in the open reply, one more each time.
    flags : int
        :data:`FLAG_NO_MEASUREMENT` or 0.
    """

    seq: int
    k: int
    number: int
    flags: int = 0

    @property
    def stepped(self) -> bool:
        """True if the law had stepped a measurement (seq and k mean something)."""
        return not self.flags & FLAG_NO_MEASUREMENT

    def pack(self) -> bytes:
        return _HEADER.pack(PROTOCOL_VERSION, CHECKPOINT, self.flags, self.seq & 0xFFFFFFFF, self.k, self.number)

    @classmethod
    def unpack(cls, data: bytes) -> "CheckpointHeader":
        """The header at the start of ``data``.

        Raises
        ------
        ProtocolError
            ``bad_length``, ``bad_version`` or ``bad_kind``.
        """
        if len(data) < CHECKPOINT_HEADER_SIZE:
            raise ProtocolError("bad_length", f"a checkpoint is at least {CHECKPOINT_HEADER_SIZE} bytes, "
                                f"got {len(data)}")
        version, kind, flags, seq, k, number = _HEADER.unpack_from(data)
        if version != PROTOCOL_VERSION:
            raise ProtocolError("bad_version", f"checkpoint version {version}, expected {PROTOCOL_VERSION}")
        if kind != CHECKPOINT:
            raise ProtocolError("bad_kind", f"record kind {kind}, expected {CHECKPOINT} (checkpoint)")
        return cls(seq, k, number, flags)


def encode_checkpoint_record(header: CheckpointHeader, blob: bytes) -> bytes:
    """The plaintext of a checkpoint record: the header, then the pool's sealed checkpoint."""
    return header.pack() + blob


def decode_checkpoint_record(plaintext: bytes) -> tuple[CheckpointHeader, bytes]:
    """The header and the blob of a checkpoint record's plaintext.

    Raises
    ------
    ProtocolError
        For a header that is not a version-4 checkpoint's, or no blob behind it.
    """
    header = CheckpointHeader.unpack(plaintext)
    blob = plaintext[CHECKPOINT_HEADER_SIZE:]
    if len(blob) <= SEAL_OVERHEAD:
        raise ProtocolError("bad_length", f"a checkpoint record carries a sealed checkpoint after its "
                            f"{CHECKPOINT_HEADER_SIZE}-byte header, got {len(blob)} bytes")
    return header, bytes(blob)


def resume_aad(instance_control_key: str, blob: bytes) -> bytes:
    """The associated data of a proof: ``RESUME_LABEL 0x00 control-key 0x00 SHA-256(blob)``."""
    return RESUME_LABEL + b"\x00" + instance_control_key.encode() + b"\x00" + hashlib.sha256(blob).digest()


def seal_proof(sid: str, instance_control_key: str, blob: bytes, replay: Sequence[bytes]) -> bytes:
    """The proof of a resume: the replayed measurement plaintexts, sealed with the session's key.

    Parameters
    ----------
    sid : str
        The session id (the key is ``protocol.session_key(sid)``).
    instance_control_key : str
        The control key of the instance the resume goes to.
    blob : bytes
        The checkpoint the resume sends.
    replay : sequence of bytes
        The 112-byte measurement records sent since the checkpoint, oldest first.
    """
    for record in replay:
        if len(record) != MEASUREMENT_SIZE:
            raise ValueError(f"a replayed measurement is {MEASUREMENT_SIZE} bytes, got {len(record)}")
    nonce = os.urandom(NONCE_SIZE)
    return nonce + AESGCM(session_key(sid)).encrypt(nonce, b"".join(replay), resume_aad(instance_control_key, blob))


def open_proof(sid: str, instance_control_key: str, blob: bytes, proof: bytes) -> list[bytes]:
    """The replayed measurement plaintexts of a proof.

    Raises
    ------
    SealError
        If the proof does not open with the session's key for this instance and blob.
    ProtocolError
        ``bad_length`` if what it holds is not whole measurement records.
    """
    if len(proof) < SEAL_OVERHEAD:
        raise SealError(f"a proof is at least {SEAL_OVERHEAD} bytes, got {len(proof)}")
    try:
        replay = AESGCM(session_key(sid)).decrypt(proof[:NONCE_SIZE], proof[NONCE_SIZE:],
                                                  resume_aad(instance_control_key, blob))
    except InvalidTag:
        raise SealError("the proof does not open with the checkpoint's session key for this instance") from None
    if len(replay) % MEASUREMENT_SIZE:
        raise ProtocolError("bad_length", f"a proof holds whole {MEASUREMENT_SIZE}-byte measurements, got "
                            f"{len(replay)} bytes")
    return [replay[at:at + MEASUREMENT_SIZE] for at in range(0, len(replay), MEASUREMENT_SIZE)]


def replay_digest(commands: Iterable[bytes]) -> str:
    """SHA-256 (hex) of the commands' v and diagnostics (bytes 16–111 of each 112-byte plaintext)."""
    digest = hashlib.sha256()
    for command in commands:
        if len(command) != COMMAND_SIZE:
            raise ValueError(f"a command is {COMMAND_SIZE} bytes, got {len(command)}")
        digest.update(command[16:])
    return digest.hexdigest()


def b64encode(data: bytes) -> str:
    """Standard base64 (RFC 4648 §4, with padding), as JSON carries bytes in this protocol."""
    return base64.b64encode(data).decode("ascii")


def b64decode(text: object, field: str) -> bytes:
    """The bytes of a base64 member; ``bad_field`` naming it if it is not base64 text."""
    if not isinstance(text, str):
        raise ProtocolError("bad_field", f"got {type(text).__name__}, expected base64 text", field)
    try:
        return base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError):
        raise ProtocolError("bad_field", "not base64 (RFC 4648, with padding)", field) from None
