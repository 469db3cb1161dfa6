"""What the instances of one pool share: the pool key, the checkpoints it seals, and notices (docs/protocol.md §4.7, §5.6).

Only the instances hold the **pool key** (32 bytes from the operator's configuration,
``wmr-controller --pool-key FILE``; docs/deployment.md). From it they derive two AES-256-GCM
keys (HKDF-SHA256, as the session key, §5.4): one seals **checkpoints** (a session's id, its
open parameters and its law's state), the other the **notices** the instances put on
``{prefix}/{pool}/notices`` to tell each other which checkpoints they issued and which were
resumed, so that an old one is refused (:class:`Freshness`). A client carries checkpoints but
can neither read nor make one, so nothing it sends can put state into a law.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import stat
import struct
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from .checkpoints import CHECKPOINT_HEADER_SIZE, CheckpointHeader
from .protocol import PROTOCOL_VERSION, ProtocolError, ServiceKeys, aead_opener, aead_sealer

__all__ = ["POOL_KEY_SIZE", "PoolKeyError", "default_pool_key_path", "load_pool_key", "Checkpoint", "PoolSealer",
           "Notice", "NOTICE_ISSUED", "NOTICE_RESUMED", "Freshness", "FRESHNESS_CAPACITY"]

POOL_KEY_SIZE = 32
#: Notice events: checkpoints issued (a batch), one checkpoint resumed.
NOTICE_ISSUED, NOTICE_RESUMED = 1, 2
#: Sessions whose checkpoint numbers an instance remembers (the oldest heard of are forgotten first).
FRESHNESS_CAPACITY = 65536

_CHECKPOINT_INFO = b"wmr-ctl-v4 checkpoint key"
_NOTICE_INFO = b"wmr-ctl-v4 notice key"
_KEY_ID_INFO = b"wmr-ctl-v4 pool key id"
_LENGTH = struct.Struct("<I")
_NOTICE_HEAD = struct.Struct("<BBH")
_NOTICE_ENTRY = struct.Struct("<16sQ")


class PoolKeyError(ValueError):
    """A pool key file that cannot be used; the message names the file and why."""


def default_pool_key_path() -> Path:
    """``$XDG_CONFIG_HOME/wmr-cosim/pool.key`` (``~/.config/wmr-cosim/pool.key``): shared by one user's instances."""
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "wmr-cosim" / "pool.key"


def _parse_key(path: Path, text: str) -> bytes:
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        key = b""
    if len(key) != POOL_KEY_SIZE:
        raise PoolKeyError(f"{path}: expected {2 * POOL_KEY_SIZE} hex digits (openssl rand -hex {POOL_KEY_SIZE})")
    return key


def load_pool_key(path: str | os.PathLike | None = None, *, create: bool = False) -> tuple[bytes, Path]:
    """The pool key in ``path`` (64 hex digits), and the file's path.

    Parameters
    ----------
    path : path or None
        The key file; None: :func:`default_pool_key_path`.
    create : bool, default False
        Create the file (mode 0600, a fresh random key) if it does not exist. Two instances
        starting at once create it once: the file appears whole or not at all (a hard link
        from a temporary file), and the one that loses the race reads the other's.

    Raises
    ------
    PoolKeyError
        For a missing file (without ``create``), one other users may read or write, or one
        that does not hold 64 hex digits.
    """
    path = Path(path) if path is not None else default_pool_key_path()
    if create and not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        temporary = path.with_name(f".{path.name}.{os.getpid()}")
        try:
            fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(os.urandom(POOL_KEY_SIZE).hex() + "\n")
            try:
                os.link(temporary, path)
            except FileExistsError:
                pass   # another instance made it first: use its key
        except OSError as exc:
            raise PoolKeyError(f"{path}: cannot create it: {exc.strerror or exc}") from None
        finally:
            try:
                os.unlink(temporary)
            except FileNotFoundError:
                pass
    try:
        mode = path.stat().st_mode
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise PoolKeyError(f"{path}: no such file (openssl rand -hex {POOL_KEY_SIZE} > {path}; chmod 600 {path})") \
            from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PoolKeyError(f"{path}: cannot read it: {getattr(exc, 'strerror', None) or exc}") from None
    if mode & (stat.S_IRWXO):
        raise PoolKeyError(f"{path}: mode {stat.filemode(mode)} lets other users at it; expected 0600, or 0640 "
                           "for the service's group (chmod o= FILE)")
    return _parse_key(path, text), path


def _derive(pool_key: bytes, info: bytes) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=info).derive(pool_key)


@dataclass(frozen=True)
class Checkpoint:
    """What a checkpoint holds: enough for another instance to go on with the session.

    Attributes
    ----------
    header : CheckpointHeader
        The last measurement stepped (seq, k) and the checkpoint's number, as its record says.
    sid : str
        The session id (never sent in clear after the open; a checkpoint carries it sealed).
    params : dict
        The open request's law part: ``controller``, ``robot``, ``h``, ``timing``, ``period``,
        ``checkpoint_every``.
    state : bytes
        The law's ``state()``.
    """

    header: CheckpointHeader
    sid: str
    params: dict
    state: bytes

    def encode(self) -> bytes:
        params = json.dumps(self.params, sort_keys=True, separators=(",", ":")).encode()
        return b"".join([self.header.pack(), bytes.fromhex(self.sid), _LENGTH.pack(len(params)), params,
                         _LENGTH.pack(len(self.state)), self.state])

    @classmethod
    def decode(cls, plaintext: bytes) -> "Checkpoint":
        """Raises ProtocolError for a plaintext that is not a checkpoint (only a pool key holder makes one)."""
        header = CheckpointHeader.unpack(plaintext)
        at = CHECKPOINT_HEADER_SIZE
        sid = plaintext[at:at + 16].hex()
        at += 16
        try:
            (length,) = _LENGTH.unpack_from(plaintext, at)
            params = json.loads(plaintext[at + 4:at + 4 + length])
            at += 4 + length
            (length,) = _LENGTH.unpack_from(plaintext, at)
        except (struct.error, ValueError) as exc:
            raise ProtocolError("bad_checkpoint", f"a malformed checkpoint: {exc}") from None
        state = plaintext[at + 4:at + 4 + length]
        if len(sid) != 32 or not isinstance(params, dict) or len(state) != length \
                or at + 4 + length != len(plaintext):
            raise ProtocolError("bad_checkpoint", "a malformed checkpoint")
        return cls(header, sid, params, bytes(state))


@dataclass(frozen=True)
class Notice:
    """One notice of an instance to the others: checkpoints issued (a batch) or one resumed."""

    event: int
    entries: tuple[tuple[str, int], ...]   # (session id, checkpoint number)
    instance: str


class PoolSealer:
    """Seals and opens checkpoints and notices with keys derived from the pool key.

    Parameters
    ----------
    pool_key : bytes
        The operator's 32-byte pool key.
    keys : ServiceKeys
        The pool's keys: a checkpoint's associated data is the pool's control key, a notice's
        the notices key, so neither crosses to another pool (or prefix) sharing the key.
    """

    def __init__(self, pool_key: bytes, keys: ServiceKeys) -> None:
        if len(pool_key) != POOL_KEY_SIZE:
            raise ValueError(f"a pool key is {POOL_KEY_SIZE} bytes, got {len(pool_key)}")
        checkpoints = AESGCM(_derive(pool_key, _CHECKPOINT_INFO))
        notices = AESGCM(_derive(pool_key, _NOTICE_INFO))
        self._seal_checkpoint = aead_sealer(checkpoints, keys.control.encode())
        self._open_checkpoint = aead_opener(checkpoints, keys.control.encode(), "the pool key")
        self._seal_notice = aead_sealer(notices, keys.notices.encode())
        self._open_notice = aead_opener(notices, keys.notices.encode(), "the pool key")
        #: 8 hex digits that name the key without revealing it (health's pool_key_id)
        self.key_id = hmac.new(pool_key, _KEY_ID_INFO, hashlib.sha256).hexdigest()[:8]

    def seal(self, checkpoint: Checkpoint) -> bytes:
        """The blob a client carries: the checkpoint sealed with the pool's checkpoint key."""
        return self._seal_checkpoint(checkpoint.encode())

    def open(self, blob: bytes) -> Checkpoint:
        """The checkpoint in a blob; SealError if the pool did not seal it, ProtocolError if malformed."""
        return Checkpoint.decode(self._open_checkpoint(blob))

    def seal_notice(self, notice: Notice) -> bytes:
        body = b"".join(_NOTICE_ENTRY.pack(bytes.fromhex(sid), number) for sid, number in notice.entries)
        return self._seal_notice(_NOTICE_HEAD.pack(PROTOCOL_VERSION, notice.event, len(notice.entries)) + body
                                 + notice.instance.encode())

    def open_notice(self, payload: bytes) -> Notice:
        """The notice in a payload; SealError if no instance of the pool sealed it, ProtocolError if malformed."""
        plaintext = self._open_notice(payload)
        if len(plaintext) < _NOTICE_HEAD.size:
            raise ProtocolError("bad_length", "a notice is too short")
        version, event, count = _NOTICE_HEAD.unpack_from(plaintext)
        end = _NOTICE_HEAD.size + count * _NOTICE_ENTRY.size
        if version != PROTOCOL_VERSION or event not in (NOTICE_ISSUED, NOTICE_RESUMED) or len(plaintext) < end:
            raise ProtocolError("bad_version", "not a notice of this protocol version")
        entries = tuple((sid.hex(), number) for sid, number in
                        (_NOTICE_ENTRY.unpack_from(plaintext, at) for at in range(_NOTICE_HEAD.size, end,
                                                                                   _NOTICE_ENTRY.size)))
        return Notice(event, entries, plaintext[end:].decode("utf-8", "replace"))


class Freshness:
    """The newest checkpoint numbers an instance knows per session, and the refusal of an older one.

    A resume's checkpoint n of a session is **stale**, and refused, when the pool has resumed
    the session from checkpoint n or a newer one (a checkpoint is good for one resume), or has
    issued checkpoint n + 2 or newer (the client must have received n + 1: checkpoint records
    of a session arrive in order; the newest may not have reached it before its instance died,
    so n + 1 being issued is not enough). It knows what this instance did and what it heard in
    notices while it ran (docs/protocol.md §4.7).

    Parameters
    ----------
    capacity : int
        Sessions remembered; past it the least recently heard of is forgotten.
    """

    def __init__(self, capacity: int = FRESHNESS_CAPACITY) -> None:
        self._capacity = capacity
        self._known: OrderedDict[str, list[int]] = OrderedDict()   # sid -> [highest issued, highest resumed]
        self._lock = threading.Lock()

    def _entry(self, sid: str) -> list[int]:
        entry = self._known.get(sid)
        if entry is None:
            entry = self._known[sid] = [0, 0]
            if len(self._known) > self._capacity:
                self._known.popitem(last=False)
        else:
            self._known.move_to_end(sid)
        return entry

    def issued(self, sid: str, number: int) -> None:
        with self._lock:
            entry = self._entry(sid)
            entry[0] = max(entry[0], number)

    def resumed(self, sid: str, number: int) -> None:
        with self._lock:
            entry = self._entry(sid)
            entry[1] = max(entry[1], number)
            entry[0] = max(entry[0], number)

    def refusal(self, sid: str, number: int) -> str | None:
        """Why checkpoint ``number`` of session ``sid`` is stale, or None if it may be resumed."""
        with self._lock:
            issued, resumed = self._known.get(sid, (0, 0))
        return self._why_stale(number, issued, resumed)

    def claim(self, sid: str, number: int) -> str | None:
        """Mark checkpoint ``number`` resumed unless it is stale (then return why), as one step."""
        with self._lock:
            issued, resumed = self._known.get(sid, (0, 0))
            refusal = self._why_stale(number, issued, resumed)
            if refusal is None:
                entry = self._entry(sid)
                entry[0], entry[1] = max(issued, number), number
        return refusal

    @staticmethod
    def _why_stale(number: int, issued: int, resumed: int) -> str | None:
        if resumed >= number:
            return f"checkpoint {number} is stale: the pool has resumed the session from checkpoint {resumed}"
        if issued >= number + 2:
            return f"checkpoint {number} is stale: the pool has issued checkpoint {issued} of the session"
        return None

    def __len__(self) -> int:
        return len(self._known)
