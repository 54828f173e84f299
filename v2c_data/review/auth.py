"""Logins of the review UI: the ``--auth`` users file and sessions that survive a server restart.

``users.json``: ``{"ana": "password", "ben": "sha256:<hex of the password>"}``, or per user
``{"password": "...", "roles": ["adjudicator"]}``. A login is a **signed session cookie**: the user name and
the login time, signed (HMAC-SHA256) with a key kept in the workspace (``WS/.review-secret``, mode 0600,
made on first use). Nothing of a session lives in the server's memory, so a restarted server (a crash,
``kill -9``) still knows every reviewer logged in before, and a page's pending decision goes on without a new
login. A session lasts :data:`SESSION_DAYS`; a user removed from the users file is logged out with the next
request. Replacing the key file logs everyone out.

Gradio keeps its logins in ``App.tokens`` (token -> user) under a cookie named after a random id per start;
:class:`Sessions` stands in for that dict, and the cookie's name is derived from the key, so both survive
restarts. The ``/login`` route (the form Gradio's login page posts) is ours and is matched before Gradio's.

>>> import tempfile
>>> sessions = Sessions(tempfile.mkdtemp(), {"ana": "pw"})
>>> token = sessions.issue("ana")
>>> sessions.get(token), sessions.get(token[:-2] + "xx"), sessions.get("junk")
('ana', None, None)
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import secrets
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from fastapi import Request

from v2c_data.workspace import WorkspaceError

SECRET_NAME = ".review-secret"
SESSION_DAYS = 30

ROLES: tuple[str, ...] = ("adjudicator",)
"""Roles a user of the ``--auth`` file may have (``adjudicator``: may record ``adjudicated`` decisions)."""


def load_users(path: str | os.PathLike) -> dict[str, str]:
    """The passwords of ``users.json`` (``{"name": "password" | "sha256:<hex>"}``, or per user
    ``{"password": ..., "roles": [...]}``); raise WorkspaceError naming the file."""
    return {name: secret for name, (secret, _) in _read_users(path).items()}


def load_roles(path: str | os.PathLike) -> dict[str, frozenset[str]]:
    """The roles of each user of ``users.json`` (empty for the plain ``"name": "password"`` form)."""
    return {name: roles for name, (_, roles) in _read_users(path).items()}


def _read_users(path: str | os.PathLike) -> dict[str, tuple[str, frozenset[str]]]:
    path = Path(path)
    try:
        users = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise WorkspaceError(f"{path}: unreadable users file ({err})") from err
    if not isinstance(users, dict) or not users:
        raise WorkspaceError(f'{path}: expected a JSON object {{"name": "password", ...}} with at least one user')
    out = {}
    for name, entry in users.items():
        roles: object = []
        if isinstance(entry, dict):
            unknown = sorted(set(entry) - {"password", "roles"})
            if unknown:
                raise WorkspaceError(f'{path}: user {name!r}: unknown key {unknown[0]!r} '
                                     '(expected "password", "roles")')
            secret, roles = entry.get("password"), entry.get("roles", [])
        else:
            secret = entry
        if not name.strip() or not name.isprintable() or not isinstance(secret, str) or not secret:
            raise WorkspaceError(f"{path}: user {name!r}: name must be printable text and password a non-empty string")
        if not isinstance(roles, list) or any(r not in ROLES for r in roles):
            raise WorkspaceError(f"{path}: user {name!r}: roles must be a list of {', '.join(ROLES)}, got "
                                 f"{str(roles)[:60]}")  # fmt: skip
        out[name] = (secret, frozenset(roles))
    return out


def check_login(users: dict[str, str]) -> Callable[[str, str], bool]:
    """A Gradio ``auth`` callable comparing in constant time (plain or ``sha256:`` passwords)."""

    def check(username: str, password: str) -> bool:
        secret = users.get(username)
        if secret is None:
            return False
        if secret.startswith("sha256:"):
            return hmac.compare_digest(hashlib.sha256(password.encode()).hexdigest(), secret[7:].lower())
        return hmac.compare_digest(password.encode(), secret.encode())

    return check


class Sessions:
    """Signed session tokens, standing in for Gradio's ``App.tokens`` dict (see the module docstring)."""

    def __init__(self, folder: str | os.PathLike, users: dict[str, str], *, days: float = SESSION_DAYS):
        self.key = _secret(Path(folder) / SECRET_NAME)
        self.users = users
        self.max_age = days * 86400
        self._issued: dict[str, str] = {}  # tokens of this process (what Gradio's logout iterates over)
        self._revoked: set[str] = set()

    @property
    def cookie_id(self) -> str:
        """The cookie name's suffix: fixed by the key, so a restarted server reads the cookies it set."""
        return hmac.new(self.key, b"cookie-id", hashlib.sha256).hexdigest()[:22]

    def _sign(self, body: str) -> str:
        return base64.urlsafe_b64encode(hmac.new(self.key, body.encode(), hashlib.sha256).digest()).decode().rstrip("=")

    def issue(self, user: str) -> str:
        body = f"{base64.urlsafe_b64encode(user.encode()).decode().rstrip('=')}.{int(time.time())}"
        token = f"{body}.{self._sign(body)}"
        self._issued[token] = user
        return token

    def get(self, token: object, default: str | None = None) -> str | None:
        if not isinstance(token, str) or token in self._revoked or token.count(".") != 2:
            return default
        body, signature = token.rsplit(".", 1)
        if not hmac.compare_digest(signature, self._sign(body)):
            return default
        name, issued = body.split(".")
        try:
            user = base64.urlsafe_b64decode(name + "=" * (-len(name) % 4)).decode()
            age = time.time() - int(issued)
        except (ValueError, UnicodeDecodeError):
            return default
        return user if user in self.users and -60 < age < self.max_age else default

    # the rest of the dict interface Gradio uses (its own login, which ours replaces, and its logout)
    def __getitem__(self, token: str) -> str:
        user = self.get(token)
        if user is None:
            raise KeyError(token)
        return user

    def __setitem__(self, token: str, user: str) -> None:
        raise KeyError("review sessions are issued by Sessions.issue (the v2c login route)")

    def __delitem__(self, token: str) -> None:
        self._revoked.add(token)
        self._issued.pop(token, None)

    def __contains__(self, token: object) -> bool:
        return self.get(token) is not None

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._issued))

    def keys(self) -> list[str]:
        return list(self._issued)


def _secret(path: Path) -> bytes:
    """The workspace's session key (32 random bytes, hex in a 0600 file), made on first use."""
    try:
        return bytes.fromhex(path.read_text().strip())
    except FileNotFoundError:
        pass
    except ValueError as err:
        raise WorkspaceError(f"{path}: not a review session key (delete it to make a new one; everyone logs in "
                             f"again) ({err})") from err  # fmt: skip
    key = secrets.token_bytes(32)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(key.hex())
    try:
        os.link(tmp, path)  # never replaces a key another process made meanwhile
    except FileExistsError:
        pass
    finally:
        tmp.unlink()
    return bytes.fromhex(path.read_text().strip())


def mount_login(app, sessions: Sessions, check: Callable[[str, str], bool]) -> None:
    """Add ``POST /login`` (the form of Gradio's login page) to ``app``, matched before Gradio's own."""
    from fastapi.responses import JSONResponse

    async def login(request: Request):
        form = await request.form()
        username, password = str(form.get("username", "")).strip(), str(form.get("password", ""))
        if not check(username, password):
            return JSONResponse({"detail": "Incorrect credentials."}, 400)
        token = sessions.issue(username)
        response = JSONResponse({"success": True})
        age = int(sessions.max_age)
        response.set_cookie(f"access-token-{sessions.cookie_id}", token, max_age=age, httponly=True,
                            samesite="none", secure=True)  # fmt: skip
        response.set_cookie(f"access-token-unsecure-{sessions.cookie_id}", token, max_age=age, httponly=True)
        return response

    for path in ("/login", "/login/"):
        app.add_api_route(path, login, methods=["POST"], include_in_schema=False)
