"""Logins of the review UI: the ``--auth`` users file and sessions that survive a server restart.

``users.json``: ``{"ana": "password", "ben": "sha256:<hex of the password>"}``, or per user
``{"password": "...", "roles": ["adjudicator"]}``. A login is a **signed session cookie**: the user name and
the login time, signed (HMAC-SHA256) with a key kept in the workspace (``WS/.review-secret``, mode 0600,
made on first use). Nothing of a session lives in the server's memory, so a restarted server (a crash,
``kill -9``) still knows every reviewer logged in before, and a page's pending decision goes on without a new
login. A session lasts :data:`SESSION_DAYS`; a user removed from the users file is logged out with the next
request. Replacing the key file logs everyone out.

The routes are ours, on the FastAPI app that also hosts Gradio's page: ``POST /login`` checks the password and
sets the cookie; :meth:`Sessions.user_of` reads it (Gradio's ``auth_dependency``, and the JSON API's login);
:class:`LoginPage` answers a page load without a login with a login form that posts there.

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
from collections.abc import Callable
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
    """The login's password check, comparing in constant time (plain or ``sha256:`` passwords)."""

    def check(username: str, password: str) -> bool:
        secret = users.get(username)
        if secret is None:
            return False
        if secret.startswith("sha256:"):
            return hmac.compare_digest(hashlib.sha256(password.encode()).hexdigest(), secret[7:].lower())
        return hmac.compare_digest(password.encode(), secret.encode())

    return check


class Sessions:
    """Signed session tokens in a cookie (see the module docstring)."""

    def __init__(self, folder: str | os.PathLike, users: dict[str, str], *, days: float = SESSION_DAYS):
        self.key = _secret(Path(folder) / SECRET_NAME)
        self.users = users
        self.max_age = days * 86400

    @property
    def cookie_names(self) -> tuple[str, str]:
        """The cookies' names (the secure one, and the one a plain-http browser keeps): fixed by the key, so a
        restarted server reads the cookies it set."""
        suffix = hmac.new(self.key, b"cookie-id", hashlib.sha256).hexdigest()[:22]
        return f"access-token-{suffix}", f"access-token-unsecure-{suffix}"

    def _sign(self, body: str) -> str:
        return base64.urlsafe_b64encode(hmac.new(self.key, body.encode(), hashlib.sha256).digest()).decode().rstrip("=")

    def issue(self, user: str) -> str:
        body = f"{base64.urlsafe_b64encode(user.encode()).decode().rstrip('=')}.{int(time.time())}"
        return f"{body}.{self._sign(body)}"

    def get(self, token: object, default: str | None = None) -> str | None:
        """The user of a token signed with this key, still in the users file and not expired; else ``default``."""
        if not isinstance(token, str) or token.count(".") != 2:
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

    def user_of(self, request: Request) -> str | None:
        """The logged-in user of ``request`` (its session cookie), or None."""
        secure, plain = self.cookie_names
        return self.get(request.cookies.get(secure) or request.cookies.get(plain))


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
    """Add ``POST /login`` (form fields ``username``, ``password``; 200 and the session cookie, or 400) to
    ``app``, and :class:`LoginPage` in front of it."""
    from fastapi.responses import JSONResponse

    async def login(request: Request):
        form = await request.form()
        username, password = str(form.get("username", "")).strip(), str(form.get("password", ""))
        if not check(username, password):
            return JSONResponse({"detail": "Incorrect credentials."}, 400)
        token = sessions.issue(username)
        response = JSONResponse({"success": True})
        age = int(sessions.max_age)
        secure, plain = sessions.cookie_names
        response.set_cookie(secure, token, max_age=age, httponly=True, samesite="none", secure=True)
        response.set_cookie(plain, token, max_age=age, httponly=True)
        return response

    for path in ("/login", "/login/"):
        app.add_api_route(path, login, methods=["POST"], include_in_schema=False)
    app.add_middleware(LoginPage, sessions=sessions)


LOGIN_FORM = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>v2c review: log in</title>
<style>body{font:16px system-ui,sans-serif;display:grid;place-items:center;min-height:90vh;margin:0}
form{display:grid;gap:.6em;min-width:16em}input,button{font:inherit;padding:.4em}#v2c-login-error{color:#b00}</style>
</head><body>
<form id="v2c-login" method="post" action="/login">
<h1>v2c review</h1>
<label>User name <input name="username" autocomplete="username" required autofocus></label>
<label>Password <input name="password" type="password" autocomplete="current-password" required></label>
<button type="submit">Log in</button>
<p id="v2c-login-error" role="alert"></p>
</form>
<script>
document.getElementById('v2c-login').addEventListener('submit', async (event) => {
  event.preventDefault();
  const said = document.getElementById('v2c-login-error');
  said.textContent = '';
  try {
    const answer = await fetch('/login', {method: 'POST', body: new FormData(event.target)});
    if (answer.ok) { location.reload(); return; }
    said.textContent = answer.status === 400 ? 'Wrong user name or password.' : `The server said ${answer.status}.`;
  } catch (err) {
    said.textContent = `The review server did not answer (${err.message}).`;
  }
});
</script>
</body></html>
"""


class LoginPage:
    """ASGI middleware: a page load (``GET /``) without a login gets :data:`LOGIN_FORM`; everything else passes
    (Gradio's routes and the JSON API answer 401 themselves)."""

    def __init__(self, app, sessions: Sessions) -> None:
        self.app = app
        self.sessions = sessions

    async def __call__(self, scope, receive, send) -> None:
        if (scope["type"] == "http" and scope["method"] in ("GET", "HEAD") and scope["path"] in ("", "/")
                and self.sessions.user_of(Request(scope)) is None):  # fmt: skip
            from fastapi.responses import HTMLResponse

            await HTMLResponse(LOGIN_FORM, headers={"Cache-Control": "no-store"})(scope, receive, send)
            return
        await self.app(scope, receive, send)
