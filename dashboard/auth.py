"""The dashboard's bearer token: where it comes from and how a request is checked.

The token comes from ``dashboard.token`` when set, else from ``dashboard.token_file``;
when neither exists one is generated (``secrets.token_urlsafe(32)``, 256 bits) and stored
in the file with mode 0600, its parent folders created. Tokens are compared in constant
time (:func:`secrets.compare_digest`) so a wrong guess reveals nothing through timing.
"""

from __future__ import annotations

import hashlib
import os
import secrets
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from services.config import RobotConfig


class TokenError(RuntimeError):
    """The token file exists but cannot be used (empty, unreadable)."""


def _read_token(path: Path) -> str | None:
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise TokenError(f"dashboard.token_file {str(path)!r} cannot be read: {exc}") from exc
    if not text:
        raise TokenError(f"dashboard.token_file {str(path)!r} is empty; delete it or fill it")
    return text


def _write_token(path: Path, token: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # O_EXCL: never overwrite a token another process has just written.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    os.chmod(path, 0o600)


def ensure_token(cfg: RobotConfig) -> tuple[str, bool]:
    """The control token and whether it was generated now.

    ``cfg.dashboard.token`` wins; else the token stored in ``cfg.dashboard.token_file``;
    else a new one is generated and stored there (mode 0600). Returns ``(token, created)``.
    """
    dash = cfg.dashboard
    if dash.token:
        return dash.token, False
    path = Path(dash.token_file)
    token = _read_token(path)
    if token is not None:
        return token, False
    token = secrets.token_urlsafe(32)
    try:
        _write_token(path, token)
    except FileExistsError:  # lost a race with another process: use its token
        stored = _read_token(path)
        if stored is None:
            raise TokenError(f"dashboard.token_file {str(path)!r} vanished") from None
        return stored, False
    return token, True


def token_matches(expected: str, presented: str | None) -> bool:
    """True when ``presented`` equals ``expected``, compared in constant time."""
    if presented is None:
        return False
    return secrets.compare_digest(expected.encode(), presented.encode())


def bearer(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header, else None."""
    if not authorization:
        return None
    scheme, _, value = authorization.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


def owner_id(token: str, client: str) -> str:
    """Lease owner of a request: a digest of the bearer token joined to the client id.

    Two tabs sharing one token are still two owners; the token itself is never stored.
    """
    digest = hashlib.sha256(token.encode()).hexdigest()[:16]
    return f"{digest}:{client}"
