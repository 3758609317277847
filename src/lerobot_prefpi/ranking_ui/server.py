"""The ranking page's HTTP server (stdlib ``http.server``, one thread per request).

One :class:`RankingServer` lives as long as its source: it serves the page, the rollout videos
and a small JSON API, and shows one iteration at a time (a :class:`RankingSession`). Between
iterations the page stays open and picks up the next one by itself.

API (all JSON):
    GET  /api/state                 the current iteration: rollouts, video URLs, draft, status
    PUT  /api/draft                 {"iteration", "token", "draft": {...}}: in-progress state
    POST /api/submit                {"iteration", "token", "mode": "pick"|"order", "picked"|"order",
                                     "success_overrides"}: 200 {"ok", "preferred", "order"} or 4xx {"error"}
    GET  /video/<token>/<episode>/<view>.mp4   (HTTP range requests supported)

Validation is server side (:mod:`lerobot_prefpi.ranking_ui.core`); the page only shows the
message. Bound to 127.0.0.1 by default; requests naming another Host are refused there (DNS
rebinding), and POST/PUT bodies must be ``application/json`` (no cross-site form posts).

Who may rank: on loopback, whoever can use this machine. Bound to any other interface the page
needs an access secret (as Jupyter's ``?token=``): the printed URL carries it
(``http://host:port/?access=<secret>``); the first request with it sets an HttpOnly cookie, and every
request after that (the API and the videos too) must carry the secret (cookie, ``?access=`` or an
``X-PrefPI-Access`` header). Without it: 403, logged with the client's address.
"""

from __future__ import annotations

import hmac
import http.cookies
import ipaddress
import json
import logging
import re
import secrets
import socket
import threading
import time
import urllib.parse
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from lerobot_prefpi.io import atomic_write_json, read_json
from lerobot_prefpi.ranking import Ranking, select_top_successful, top_m
from lerobot_prefpi.ranking_ui import core
from lerobot_prefpi.ranking_ui.episodes import RolloutInfo

logger = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).parent / "static"
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8", ".svg": "image/svg+xml"}
MAX_BODY = 1 << 20
ACCESS_COOKIE = "prefpi_access"
_VIDEO_RE = re.compile(r"^/video/([0-9a-f]+)/(\d+)/([A-Za-z0-9_.-]+)\.mp4$")


@dataclass
class RankingSession:
    """One iteration on the page. ``success``: episode -> the driver's verdict (before marks)."""

    iteration: int
    iteration_dir: Path
    rollouts: list[RolloutInfo]
    success: dict[int, bool]
    top_fraction: float
    source: str = "web"
    token: str = field(default_factory=lambda: secrets.token_hex(8))
    status: str = "preparing"  # preparing (encoding videos) -> ranking -> submitted
    encoded: int = 0
    video_error: str = ""
    ranking: Ranking | None = None
    submitted: threading.Event = field(default_factory=threading.Event)

    def state(self) -> dict[str, Any]:
        draft = read_json(core.draft_path(self.iteration_dir))
        if not isinstance(draft, dict) or draft.get("iteration") != self.iteration:
            draft = None
        out = {
            "status": self.status, "iteration": self.iteration, "token": self.token,
            "iteration_dir": str(self.iteration_dir), "top_fraction": self.top_fraction,
            # how many the driver selects for each possible number of successful rollouts (the page
            # recounts as a person marks success; the rule is the driver's, lerobot_prefpi.ranking.top_m)
            "top_m": [top_m(n, self.top_fraction) for n in range(len(self.rollouts) + 1)],
            "progress": {"done": self.encoded, "total": len(self.rollouts)}, "video_error": self.video_error,
            "rollouts": [{
                "episode": r.episode, "success": self.success[r.episode], "detected": r.detected,
                "metrics": r.metrics, "length": r.length, "failure_reason": r.failure_reason,
                "videos": {v: f"/video/{self.token}/{r.episode}/{v}.mp4" for v in r.videos},
            } for r in self.rollouts],
            "draft": draft["draft"] if draft else None,
        }
        if self.ranking is not None:
            out["submitted"] = {"order": self.ranking.order,
                                "preferred": select_top_successful(self.ranking, self.success, self.top_fraction),
                                "success_overrides": {str(k): v for k, v in self.ranking.success_overrides.items()}}
        return out


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"

    def log_message(self, fmt, *args):  # noqa: D401 - quiet: the driver's log is for the run
        logger.debug("%s %s", self.address_string(), fmt % args)

    # ---- plumbing ----------------------------------------------------------------------------

    def _send(self, status: int, body: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, data: Any) -> None:
        self._send(status, json.dumps(data).encode(), "application/json")

    def _error(self, status: int, message: str) -> None:
        self._json(status, {"ok": False, "error": message})

    def _access_ok(self) -> bool:
        """The access secret, when the page is off loopback (cookie, ?access= or header)."""
        secret = self.server.secret
        if secret is None:
            return True
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(self.path).query)
        cookies = http.cookies.SimpleCookie(self.headers.get("Cookie") or "")
        given = [*query.get("access", []), self.headers.get("X-PrefPI-Access") or "",
                 cookies[ACCESS_COOKIE].value if ACCESS_COOKIE in cookies else ""]
        if any(hmac.compare_digest(g.encode(), secret.encode()) for g in given if g):
            return True
        logger.warning("ranking page: refused %s %s from %s (no or wrong access secret)", self.command,
                       self.path.split("?", 1)[0], self.client_address[0])
        return False

    def _allowed(self) -> bool:
        """Host and access checks for every request; sends the 403 when refused."""
        if not self._host_ok():
            self._error(HTTPStatus.FORBIDDEN, "unexpected Host header")
            return False
        if not self._access_ok():
            self._error(HTTPStatus.FORBIDDEN, "this ranking page needs its access secret: open the URL the driver "
                                              "printed (…/?access=…)")
            return False
        return True

    def _host_ok(self) -> bool:
        if not self.server.loopback_only:
            return True
        host = (self.headers.get("Host") or "").strip()
        name = host.rsplit(":", 1)[0].strip("[]") if not host.startswith("[") else host[1:].split("]")[0]
        return name in ("localhost", "127.0.0.1", "::1")

    def _body(self) -> Any:
        if not (self.headers.get("Content-Type") or "").startswith("application/json"):
            raise core.SubmissionError("send the body as application/json.")
        n = int(self.headers.get("Content-Length") or 0)
        if n > MAX_BODY:
            raise core.SubmissionError(f"request body too large ({n} bytes).")
        try:
            return json.loads(self.rfile.read(n) or b"null")
        except json.JSONDecodeError as e:
            raise core.SubmissionError(f"the body is not valid JSON ({e}).") from None

    # ---- routes ------------------------------------------------------------------------------

    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        if not self._allowed():
            return
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            cookie = None if self.server.secret is None else (
                f"{ACCESS_COOKIE}={self.server.secret}; HttpOnly; SameSite=Strict; Path=/")
            return self._static("index.html", cookie=cookie)
        if path.startswith("/static/"):
            return self._static(path[len("/static/"):])
        if path == "/api/state":
            session = self.server.session
            if session is None:
                return self._json(200, {"status": "idle", "message": self.server.idle_message})
            return self._json(200, session.state())
        m = _VIDEO_RE.match(path)
        if m:
            return self._video(m.group(1), int(m.group(2)), m.group(3))
        self._error(HTTPStatus.NOT_FOUND, f"no such page: {path}")

    def do_PUT(self) -> None:
        if not self._allowed():
            return
        if self.path != "/api/draft":
            return self._error(HTTPStatus.NOT_FOUND, f"no such endpoint: {self.path}")
        try:
            data = self._body()
            session = self._current(data)
        except core.SubmissionError as e:
            return self._error(HTTPStatus.CONFLICT, str(e))
        if not isinstance(data.get("draft"), dict):
            return self._error(HTTPStatus.BAD_REQUEST, "draft must be an object")
        if session.status != "submitted":
            atomic_write_json(core.draft_path(session.iteration_dir),
                              {"iteration": session.iteration, "draft": data["draft"]})
        self._json(200, {"ok": True})

    def do_POST(self) -> None:
        if not self._allowed():
            return
        if self.path != "/api/submit":
            return self._error(HTTPStatus.NOT_FOUND, f"no such endpoint: {self.path}")
        try:
            data = self._body()
            with self.server.lock:
                session = self._current(data)
                if session.status == "submitted":
                    raise core.SubmissionError(f"iteration {session.iteration} was already submitted; "
                                               "the driver has moved on.")
                ranking = core.ranking_from_submission(data, session.success, session.top_fraction,
                                                       source=session.source)
                core.write_pending(session.iteration_dir, session.iteration, ranking, mode=data.get("mode"))
                session.ranking, session.status = ranking, "submitted"
        except core.SubmissionError as e:
            logger.info("ranking page: refused a submission: %s", e)
            return self._error(HTTPStatus.UNPROCESSABLE_ENTITY, str(e))
        preferred = select_top_successful(ranking, session.success, session.top_fraction)
        logger.info("ranking page: iteration %d submitted, preferred %s", session.iteration, preferred)
        try:
            self._json(200, {"ok": True, "iteration": session.iteration, "order": ranking.order,
                             "preferred": preferred})
        finally:  # saved already; wake the driver only after the page has its answer
            session.submitted.set()

    def _current(self, data: Any) -> RankingSession:
        session = self.server.session
        if not isinstance(data, dict):
            raise core.SubmissionError("the body must be a JSON object.")
        if session is None:
            raise core.SubmissionError("no iteration is waiting for a ranking right now.")
        if data.get("iteration") != session.iteration or data.get("token") != session.token:
            raise core.SubmissionError(
                f"this page shows iteration {data.get('iteration')} of an earlier session, but the driver is now "
                f"ranking iteration {session.iteration}: reload the page.")
        return session

    def _static(self, name: str, cookie: str | None = None) -> None:
        path = (STATIC_DIR / name).resolve()
        if path.parent != STATIC_DIR.resolve() or not path.is_file() or path.suffix not in STATIC_TYPES:
            return self._error(HTTPStatus.NOT_FOUND, f"no such file: {name}")
        self._send(200, path.read_bytes(), STATIC_TYPES[path.suffix], {"Set-Cookie": cookie} if cookie else None)

    def _video(self, token: str, episode: int, view: str) -> None:
        session = self.server.session
        r = None if session is None or session.token != token else next(
            (r for r in session.rollouts if r.episode == episode), None)
        path = r.videos.get(view) if r is not None else None
        if path is None or not Path(path).is_file():
            return self._error(HTTPStatus.NOT_FOUND, f"no video {view} for episode {episode}")
        data = Path(path).read_bytes()
        size, rng = len(data), self.headers.get("Range")
        m = re.match(r"bytes=(\d*)-(\d*)$", rng or "")
        if m and (m.group(1) or m.group(2)):
            if m.group(1):
                start, end = int(m.group(1)), int(m.group(2) or size - 1)
            else:  # suffix range: the last N bytes
                start, end = max(0, size - int(m.group(2))), size - 1
            end = min(end, size - 1)
            if start > end:
                return self._send(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE, b"", "video/mp4",
                                  {"Content-Range": f"bytes */{size}"})
            return self._send(HTTPStatus.PARTIAL_CONTENT, data[start:end + 1], "video/mp4",
                              {"Accept-Ranges": "bytes", "Content-Range": f"bytes {start}-{end}/{size}"})
        self._send(200, data, "video/mp4", {"Accept-Ranges": "bytes"})


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    session: RankingSession | None = None
    loopback_only = True
    secret: str | None = None
    idle_message = "Waiting for the driver's rollouts; they will show here when they are ready."

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.lock = threading.Lock()


class RankingServer:
    """Serves the ranking page on ``host:port`` (``port=0``: a free port) from a daemon thread.

    Use :meth:`show` to put an iteration on the page and :meth:`wait` for the person's ranking.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        try:
            self._httpd = _Server((host, port), _Handler)
        except OSError as e:
            raise OSError(f"the ranking page cannot listen on {host}:{port} ({e}); choose another "
                          "--preference.port (0 picks a free one).") from e
        self._httpd.loopback_only = _is_loopback(host)
        # off loopback, an access secret (in the printed URL) guards every request
        self._httpd.secret = None if self._httpd.loopback_only else secrets.token_urlsafe(18)
        self.host, self.port = host, self._httpd.server_address[1]
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="prefpi-ranking-page", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The page's URL, with its access secret when the page is off loopback."""
        host = self.host
        if host in ("", "0.0.0.0", "::"):  # every interface: name this machine for the others
            host = socket.gethostname() or "127.0.0.1"
        access = "" if self._httpd.secret is None else f"?access={self._httpd.secret}"
        return f"http://{host if ':' not in host else f'[{host}]'}:{self.port}/{access}"

    @property
    def secret(self) -> str | None:
        return self._httpd.secret

    @property
    def loopback_only(self) -> bool:
        return self._httpd.loopback_only

    @property
    def session(self) -> RankingSession | None:
        return self._httpd.session

    def show(self, session: RankingSession, fps: int = 10) -> RankingSession:
        """Put ``session`` on the page and encode its videos in the background."""
        self._httpd.session = session
        threading.Thread(target=self._encode, args=(session, fps), name="prefpi-encode", daemon=True).start()
        return session

    def _encode(self, session: RankingSession, fps: int) -> None:
        from lerobot_prefpi.ranking_ui.video import encode_episode_videos

        for r in session.rollouts:
            try:
                r.videos = encode_episode_videos(session.iteration_dir, r.episode, fps=fps)
            except Exception as e:  # the person can still rank from metrics; say why there is no video
                logger.exception("could not encode the videos of episode %d", r.episode)
                session.video_error = f"episode {r.episode}: {type(e).__name__}: {e}"
            session.encoded += 1
        if session.status == "preparing":
            session.status = "ranking"

    def wait(self, session: RankingSession, timeout_s: float = 0.0) -> Ranking:
        """Block until the person submits (``timeout_s`` <= 0: no limit)."""
        deadline = time.monotonic() + timeout_s if timeout_s > 0 else None
        while not session.submitted.wait(0.25):
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(
                    f"no ranking was submitted for iteration {session.iteration} within {timeout_s:g} s "
                    f"(page {self.url}). The person's draft is kept in {core.draft_path(session.iteration_dir)}; "
                    "rerun with --resume=true to ask again, or raise --preference.timeout_s.")
        return session.ranking  # set before the event

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
