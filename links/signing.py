"""Optional MAVLink 2 message signing (32-byte key, SHA-256 truncated signature, 13-byte trailer).

The key comes from a file or an environment variable, in any of the forms the MAVLink tools use:
32 raw bytes, 64 hex digits, or a passphrase (key = SHA-256(passphrase), MAVProxy's convention).
A signed endpoint signs everything it sends and drops — and counts — every incoming packet that
is unsigned (``LinkStats.rx_unsigned``), signed with another key (``rx_signature_mismatch``), or
correctly signed but replayed or too old (``rx_replayed``); ``rx_bad_signature`` is their sum.
The signature is checked before the timestamp is (links.transport's codec): a forged frame can
never advance a stream's timestamp. The key is never logged. MAVSDK has no signing support.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from pathlib import Path

from links.transport import MavEndpoint

log = logging.getLogger(__name__)

SIGNING_EPOCH = 1420070400  # 2015-01-01T00:00:00Z
DEFAULT_ENV = "MAVLINK_SIGNING_KEY"


class SigningError(Exception):
    """A key that cannot be read or decoded."""


def decode_key(data: bytes | str) -> bytes:
    """32 raw bytes, 64 hex digits, or a passphrase -> the 32-byte key."""
    if isinstance(data, bytes) and len(data) == 32:
        return data
    text = data.decode("utf-8", "strict").strip() if isinstance(data, bytes) else data.strip()
    if not text:
        raise SigningError("empty signing key")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def load_key(path: str | os.PathLike | None = None, env: str | None = DEFAULT_ENV) -> bytes | None:
    """The key from a file (if given) else the environment variable; None when neither is set."""
    if path is not None:
        try:
            raw = Path(path).read_bytes()
        except OSError as e:
            raise SigningError(f"signing key file {path}: {e.strerror or e}") from e
        if len(raw) == 32:
            return raw
        try:
            return decode_key(raw)
        except UnicodeDecodeError:
            raise SigningError(f"signing key file {path}: not 32 raw bytes, hex or text") from None
    if env and os.environ.get(env):
        return decode_key(os.environ[env])
    return None


def signing_timestamp(now: float | None = None) -> int:
    """MAVLink signing time: 10 us units since 2015-01-01."""
    now = time.time() if now is None else now
    return int(max(0.0, now - SIGNING_EPOCH) * 100_000)


def sign_with(mav, key: bytes, link_id: int = 0, sign_outgoing: bool = True):
    """Set a pymavlink MAVLink codec's signing state: the key, its link id, the timestamp from
    now; returns that state (pymavlink's MAVLinkSigning)."""
    if len(key) != 32:
        raise SigningError(f"signing key must be 32 bytes, got {len(key)}")
    s = mav.signing
    s.secret_key = key
    s.sign_outgoing = sign_outgoing
    s.link_id = link_id & 0xFF
    s.timestamp = signing_timestamp()
    return s


def enable_signing(endpoint: MavEndpoint, key: bytes, link_id: int = 0) -> None:
    """Sign everything sent on the endpoint; drop (and count) unsigned / badly signed input."""
    s = sign_with(endpoint.mav, key, link_id)
    s.allow_unsigned_callback = None
    endpoint.require_signing = True
    log.info("%s: signing enabled (link id %d)", endpoint.address, s.link_id)
