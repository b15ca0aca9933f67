"""The single-owner teleop lease (pure: time passes in as host monotonic nanoseconds).

One operator at a time drives the robot. A request takes the lease when it is free or has
lapsed, renews it when it already holds it, and is refused while another owner holds a
lease that has not lapsed. A lease lapses ``ttl_ms`` after its last renewal:
``expires_ns = now_ns + ttl_ms * 1e6``; it is held while ``now_ns < expires_ns``.
The same instant is what actuation checks on every :class:`TeleopCommand`
(``stamp_ns + ttl_ms`` in the future), so lease and override lapse together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Verdict = Literal["taken", "renewed", "busy", "stale"]


@dataclass(frozen=True, slots=True)
class Holder:
    """Who holds the lease, until when (host monotonic ns), and its last sequence number."""

    owner: str
    client: str
    expires_ns: int
    last_seq: int


class TeleopLease:
    """Single-owner lease with a time to live, renewed by each accepted request."""

    def __init__(self) -> None:
        self._holder: Holder | None = None

    def holder(self, now_ns: int) -> Holder | None:
        """The current holder, or None when the lease is free or has lapsed at ``now_ns``."""
        h = self._holder
        if h is not None and now_ns >= h.expires_ns:
            self._holder = h = None
        return h

    def acquire(self, owner: str, client: str, seq: int, ttl_ms: int, now_ns: int) -> Verdict:
        """Take or renew the lease for ``ttl_ms`` from ``now_ns``.

        Returns ``"taken"`` (it was free or lapsed), ``"renewed"`` (same owner, newer
        ``seq``), ``"busy"`` (another owner holds it: nothing changes) or ``"stale"`` (same
        owner but ``seq`` not above the last accepted one: a reordered request, ignored).
        """
        h = self.holder(now_ns)
        expires = now_ns + ttl_ms * 1_000_000
        if h is None:
            self._holder = Holder(owner, client, expires, seq)
            return "taken"
        if h.owner != owner:
            return "busy"
        if seq <= h.last_seq:
            return "stale"
        self._holder = Holder(owner, client, expires, seq)
        return "renewed"

    def release(self, owner: str, now_ns: int) -> bool:
        """Give the lease up; False (nothing changes) unless ``owner`` holds it now."""
        h = self.holder(now_ns)
        if h is None or h.owner != owner:
            return False
        self._holder = None
        return True
