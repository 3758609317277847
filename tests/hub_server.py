"""A loopback server speaking (the needed part of) the Hugging Face Hub HTTP API.

Standard library only (``http.server.ThreadingHTTPServer``), bound to ``127.0.0.1`` on an
ephemeral port, state in memory. It lets the *real* ``huggingface_hub`` client - and LeRobot on
top of it - push and pull datasets and models without any network.

What it implements (``{t}`` = ``models`` | ``datasets`` | ``spaces``, ``{repo}`` = ``ns/name``)::

    GET    /api/whoami-v2                       POST /api/validate-yaml (always valid)
    POST   /api/repos/create    (409 if exists) DELETE /api/repos/delete
    GET    /api/agent-harnesses (empty registry, so the client never looks elsewhere)
    GET    /api/{t}/{repo}[/revision/{rev}]     repo info: id, sha, siblings (+size/blobId with ?blobs)
    GET    /api/{t}/{repo}/refs                 branches, tags, converts, pullRequests
    GET    /api/{t}/{repo}/tree/{rev}[/{path}]  ?recursive, Link-header pagination (page_size)
    GET    /api/{t}/{repo}/commits/{rev}        first-parent history
    POST   /api/{t}/{repo}/preupload/{rev}      always answers uploadMode "regular" (+ remote oid)
    POST   /api/{t}/{repo}/commit/{rev}         NDJSON: header, file (base64), deletedFile, deletedFolder
    POST   /api/{t}/{repo}/branch/{name}        {"startingPoint": rev}; DELETE removes it
    POST   /api/{t}/{repo}/tag/{rev}            {"tag": name}; DELETE /api/{t}/{repo}/tag/{name}
    HEAD/GET /[datasets/|spaces/]{repo}/resolve/{rev}/{path}  X-Repo-Commit, ETag, Content-Length, Range

Semantics follow the real Hub where the client relies on them: a new repo gets an "initial
commit" holding ``.gitattributes`` on ``main``; file oids are git blob sha1s (so the client's
"file unchanged, skip it" logic works); commit shas are 40 hex digits; every commit is an
immutable snapshot (old revisions stay readable); errors carry ``X-Error-Code``
(``RepoNotFound``, ``RevisionNotFound``, ``EntryNotFound``) so the client raises its proper
exception types. Like the Hub: committing to a branch that does not exist is a 404
(``RevisionNotFound``) unless ``create_branch_on_commit=True``; ``create_branch`` from a
``startingPoint`` that does not resolve is a 404 (``RevisionNotFound``), a branch/tag that
exists is a 409; writes need ``Authorization: Bearer <token>`` (401 otherwise, or for a wrong
token when the server was given one); private repos are hidden (404) from anonymous readers.
Not implemented (clear 4xx/501 instead): LFS/xet uploads (``lfsFile`` ops), ``create_pr``,
``paths-info``, Spaces runtime, discussions, namespace permissions (any namespace is writable).

Pointing the client at it
-------------------------
``huggingface_hub`` reads ``HF_ENDPOINT``, ``HF_HUB_OFFLINE`` and ``HF_HUB_DISABLE_XET`` *once, at
import* into ``huggingface_hub.constants`` (plus derived ``HUGGINGFACE_CO_URL_TEMPLATE`` and
``HF_URL_HOSTS``), and ``huggingface_hub.hf_api.api`` - the ``HfApi`` behind the module-level
functions (``huggingface_hub.upload_file``, used by ``DatasetCard.push_to_hub``) - copied the
endpoint when it was built. Everything else (``HfApi()``, ``snapshot_download``,
``hf_hub_download``, LeRobot, which only builds ``HfApi()`` at call time) reads
``constants.*`` at call time, and ``HF_TOKEN`` is read from ``os.environ`` at call time.
So, in the *same process* (what the ``hub_server`` fixture does), ``LoopbackHub.patch_client``:

* sets those ``constants`` (ENDPOINT, URL template, URL hosts, HF_HUB_OFFLINE=False,
  HF_HUB_DISABLE_XET=True, optionally HF_HUB_CACHE) and the env vars (``HF_ENDPOINT``,
  ``HF_TOKEN``, ``HF_HUB_OFFLINE=0``, ``HF_HUB_DISABLE_XET=1``) for child processes;
* re-points every module-level ``HfApi`` instance found in ``sys.modules`` (``hf_api.api``
  included) and the two module-level ``ENDPOINT`` copies (``utils._git_credential``,
  ``cli.auth``);
* installs an HTTP client factory (``huggingface_hub.set_client_factory``) whose client ignores
  proxy env vars, has a finite timeout, and **refuses any request not addressed to this server**
  (raises ``LoopbackEscapeError``) - so a test can never reach the real Hub or anything else.
  One exception is rewritten rather than refused: ``RepoCard.validate`` (called by
  ``DatasetCard.push_to_hub``, hence by ``LeRobotDataset.push_to_hub``) posts to a *hard-coded*
  ``https://huggingface.co/api/validate-yaml`` whatever ``HF_ENDPOINT`` says; that request is
  sent to this server instead. Without the guard, that push reaches the internet (or fails
  when there is none);
* pre-seeds the agent-harness registry as empty (otherwise the first request would fetch it
  and cache it under ``HF_HOME``);
* optionally redirects LeRobot's ``HF_LEROBOT_HUB_CACHE`` (already-imported module copies) and
  ``HF_HUB_CACHE`` into a temp dir, so ``root=None`` loads stay out of ``~/.cache``.

All of it is undone on exit. For a *subprocess*, pass ``env=hub.subprocess_env(hf_home=tmp)``:
the fresh interpreter reads HF_ENDPOINT/HF_TOKEN/HF_HUB_OFFLINE=0/HF_HUB_DISABLE_XET=1 at import,
and a generated ``sitecustomize`` on ``PYTHONPATH`` installs the same guard (``guard=False`` to
skip it). ``helpers.run_cli(args, env=hub.subprocess_env(...))`` works: its ``env`` overrides
its ``HF_HUB_OFFLINE=1``.

Usage::

    from hub_server import hub_server            # the fixture (or in conftest.py)

    def test_push(hub_server, tmp_path):          # server running, client patched
        ds.push_to_hub(branch="iter_000")
        hub_server.refs("me/ds", "dataset")       # inspect server state directly

    with LoopbackHub() as hub, hub.patch_client():   # outside pytest
        ...
"""

from __future__ import annotations

import base64
import collections
import contextlib
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
import threading
import time
import traceback
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, quote, unquote, urlencode

__all__ = ["LoopbackHub", "LoopbackEscapeError", "HubError", "hub_server", "git_blob_sha"]

HOST = "127.0.0.1"
DEFAULT_TOKEN = "hf_loopback_dummy_token"
DEFAULT_USER = "loopback-user"
_TYPES = {"models": "model", "datasets": "dataset", "spaces": "space"}
_URL_PREFIX = {"model": "", "dataset": "datasets/", "space": "spaces/"}
_BRANCH_RE = re.compile(r"^(?!refs/)(?!/)(?!.*//)(?!.*\.\.)[A-Za-z0-9._\-/]+(?<!/)(?<!\.lock)$")
_SHA_RE = re.compile(r"^[0-9a-f]{40}$")
# What the Hub puts in a new repo's first commit (abridged; same format).
_GITATTRIBUTES = "".join(
    f"{pat} filter=lfs diff=lfs merge=lfs -text\n"
    for pat in ("*.7z", "*.arrow", "*.bin", "*.ckpt", "*.gz", "*.h5", "*.joblib", "*.model", "*.npy", "*.npz",
                "*.onnx", "*.parquet", "*.pb", "*.pickle", "*.pkl", "*.pt", "*.pth", "*.safetensors", "*.tar",
                "*.tflite", "*.zip", "*.zst", "*tfevents*", "*.mp4", "*.png", "*.jpg")
).encode()


class HubError(Exception):
    """An HTTP error answer: status, message, optional ``X-Error-Code``."""

    def __init__(self, status: int, message: str, code: str | None = None, headers: dict | None = None,
                 extra: dict | None = None):
        super().__init__(message)
        self.status, self.message, self.code, self.headers = status, message, code, headers or {}
        self.extra = extra or {}  # more fields of the JSON error body


class LoopbackEscapeError(RuntimeError):
    """A patched client tried to reach an address other than the loopback hub."""


# The client guard, as source so the same code also runs as a child's ``sitecustomize``.
_GUARD_SOURCE = '''
# Generated by tests/hub_server.py: point huggingface_hub's HTTP client at a loopback hub only.
def _client_factory(endpoint, escape_error=RuntimeError):
    import httpx
    from urllib.parse import urlsplit
    from huggingface_hub.utils import _http

    parts = urlsplit(endpoint)
    host, port = parts.hostname, parts.port
    hub_hosts = ("huggingface.co", "hub-ci.huggingface.co")

    def guard(request):
        url = request.url
        # huggingface_hub's RepoCard.validate posts to a hard-coded https://huggingface.co/api/validate-yaml
        if url.host in hub_hosts and url.path == "/api/validate-yaml":
            request.url = url.copy_with(scheme=parts.scheme, host=host, port=port)
            request.headers["Host"] = parts.netloc
            url = request.url
        if url.host != host or url.port != port:
            raise escape_error(f"blocked request to {url} (only {endpoint} is reachable)")

    def factory():
        return httpx.Client(event_hooks={"request": [_http.hf_request_event_hook, guard]},
                            follow_redirects=True, timeout=httpx.Timeout(60.0), trust_env=False)

    return factory


def _install_from_env():
    import os

    endpoint = os.environ.get("LOOPBACK_HUB_ENDPOINT")
    if endpoint:
        import huggingface_hub

        huggingface_hub.set_client_factory(_client_factory(endpoint))
'''
_guard_ns: dict = {}
exec(compile(_GUARD_SOURCE, "<hub_server guard>", "exec"), _guard_ns)


def _client_factory(endpoint: str):
    return _guard_ns["_client_factory"](endpoint, LoopbackEscapeError)


def git_blob_sha(data: bytes) -> str:
    """The git object id of a blob (what the Hub reports as a regular file's oid)."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _now() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t * 1000) % 1000:03d}Z"


@dataclass(frozen=True)
class Commit:
    sha: str
    parent: str | None
    files: dict  # path -> blob oid; never mutated after creation (copy-on-write)
    title: str
    message: str
    date: str
    author: str


@dataclass
class Repo:
    repo_type: str
    repo_id: str
    private: bool
    created_at: str
    commits: dict = field(default_factory=dict)  # sha -> Commit
    branches: dict = field(default_factory=dict)  # name -> sha
    tags: dict = field(default_factory=dict)  # name -> sha

    @property
    def url_path(self) -> str:
        return _URL_PREFIX[self.repo_type] + self.repo_id


class LoopbackHub:
    """The server. Use as a context manager; ``endpoint`` is ``http://127.0.0.1:<port>``.

    Args:
        token: the only accepted bearer token (``None``: accept any non-empty token).
        username: what ``whoami`` reports and the namespace of repos created without one.
        create_branch_on_commit: commit to a missing branch creates it from ``main`` (the real
            Hub answers 404; keep ``False`` to catch clients that forget ``create_branch``).
        tree_page_size: entries per page of tree listings (the Hub uses 1000).
        max_body_bytes: largest accepted request body (413 above).
    """

    def __init__(self, *, token: str | None = DEFAULT_TOKEN, username: str = DEFAULT_USER,
                 create_branch_on_commit: bool = False, tree_page_size: int = 1000,
                 max_body_bytes: int = 512 * 1024 * 1024, request_timeout_s: float = 30.0):
        self.token, self.username = token, username
        self.create_branch_on_commit = create_branch_on_commit
        self.tree_page_size = max(1, int(tree_page_size))
        self.max_body_bytes = int(max_body_bytes)
        self.request_timeout_s = float(request_timeout_s)
        self.repos: dict[tuple[str, str], Repo] = {}
        self.blobs: dict[str, bytes] = {}
        self.requests: collections.deque = collections.deque(maxlen=10_000)  # (method, path, status)
        self.errors: list[str] = []  # tracebacks of 500s (a server bug, never a client error)
        self.unrouted: list[tuple[str, str]] = []  # (method, path) the server has no route for
        self.faults: list[dict] = []  # injected failures, consumed in order (see fail_next / drop_next)
        self._lock = threading.RLock()
        self._counter = 0
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._site_dir: str | None = None
        self.endpoint = ""

    # ------------------------------------------------------------------ fault injection
    def fail_next(self, times: int, status: int = 500, *, match: str = "", headers: dict | None = None) -> None:
        """The next ``times`` requests whose path contains ``match`` answer ``status`` (with ``headers``,
        e.g. ``{"Retry-After": "1"}`` for a 429) instead of being handled."""
        with self._lock:
            self.faults.append({"times": times, "status": status, "match": match, "headers": headers or {}})

    def drop_next(self, times: int, *, match: str = "") -> None:
        """The next ``times`` matching requests are read, then the connection is closed without an
        answer (a connection dropped half-way through an upload)."""
        with self._lock:
            self.faults.append({"times": times, "drop": True, "match": match})

    def _take_fault(self, method: str, path: str) -> dict | None:
        with self._lock:
            for fault in self.faults:
                if fault["times"] > 0 and fault["match"] in path:
                    fault["times"] -= 1
                    return fault
        return None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> LoopbackHub:
        if self._httpd is not None:
            return self
        hub = self

        class Handler(_Handler):
            pass

        Handler.hub = hub
        Handler.timeout = self.request_timeout_s
        httpd = ThreadingHTTPServer((HOST, 0), Handler)
        httpd.daemon_threads = True
        self._httpd = httpd
        self.port = httpd.server_address[1]
        self.endpoint = f"http://{HOST}:{self.port}"
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                        name=f"loopback-hub-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        httpd, self._httpd = self._httpd, None
        if httpd is None:
            return
        httpd.shutdown()
        httpd.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._site_dir is not None:
            shutil.rmtree(self._site_dir, ignore_errors=True)
            self._site_dir = None

    def __enter__(self) -> LoopbackHub:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ client wiring
    def subprocess_env(self, base: dict | None = None, *, hf_home: str | os.PathLike | None = None,
                       guard: bool = True) -> dict:
        """Env for a child Python process that should talk to this server.

        ``base``: the env to extend (default: ``os.environ``). ``hf_home``: sets ``HF_HOME`` and
        ``HF_LEROBOT_HOME`` under it (caches, token files). ``guard``: prepend a generated
        ``sitecustomize`` to ``PYTHONPATH`` that installs the same client guard as
        ``patch_client`` (only this server reachable; the Hub URL that ``huggingface_hub``
        hard-codes for dataset-card validation is rewritten to this server).
        """
        env = dict(os.environ if base is None else base)
        env.update({"HF_ENDPOINT": self.endpoint, "HF_TOKEN": self.token or DEFAULT_TOKEN,
                    "HF_HUB_OFFLINE": "0", "HF_HUB_DISABLE_XET": "1", "HF_HUB_DISABLE_TELEMETRY": "1"})
        for var in ("NO_PROXY", "no_proxy"):
            hosts = [h for h in (env.get(var) or os.environ.get(var, "")).split(",") if h]
            env[var] = ",".join(dict.fromkeys([*hosts, HOST, "localhost"]))
        for var in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "http_proxy", "https_proxy", "all_proxy"):
            env[var] = ""
        if hf_home is not None:
            env["HF_HOME"] = str(hf_home)
            env["HF_LEROBOT_HOME"] = str(Path(hf_home) / "lerobot")
        if guard:
            if self._site_dir is None:
                self._site_dir = tempfile.mkdtemp(prefix="loopback_hub_site_")
                Path(self._site_dir, "sitecustomize.py").write_text(_GUARD_SOURCE + "\n_install_from_env()\n")
            env["LOOPBACK_HUB_ENDPOINT"] = self.endpoint
            env["PYTHONPATH"] = os.pathsep.join(p for p in (self._site_dir, env.get("PYTHONPATH")) if p)
        return env

    @contextlib.contextmanager
    def patch_client(self, *, cache_dir: str | os.PathLike | None = None, token: str | None = None):
        """Point the already-imported ``huggingface_hub`` (and LeRobot) of this process at the server.

        ``cache_dir``: if given, ``HF_HUB_CACHE`` and LeRobot's ``HF_LEROBOT_HUB_CACHE`` go there.
        """
        import huggingface_hub  # noqa: F401  (make sure it is imported before patching)
        from huggingface_hub import constants
        from huggingface_hub.hf_api import HfApi
        from huggingface_hub.utils import _http

        token = token or self.token or DEFAULT_TOKEN
        undo: list = []

        def setattr_(obj, name, value):
            missing = object()
            old = getattr(obj, name, missing)
            undo.append(lambda: delattr(obj, name) if old is missing else setattr(obj, name, old))
            setattr(obj, name, value)

        def setenv(name, value):
            old = os.environ.get(name)
            undo.append(lambda: os.environ.pop(name, None) if old is None else os.environ.__setitem__(name, old))
            os.environ[name] = value

        try:
            for k, v in self.subprocess_env({}, guard=False).items():
                setenv(k, v)
            setenv("HF_TOKEN", token)
            old_endpoint = constants.ENDPOINT
            setattr_(constants, "ENDPOINT", self.endpoint)
            setattr_(constants, "HUGGINGFACE_CO_URL_TEMPLATE",
                     self.endpoint + "/{repo_id}/resolve/{revision}/{filename}")
            setattr_(constants, "HF_URL_HOSTS", frozenset(constants.HF_URL_HOSTS | {HOST}))
            setattr_(constants, "HF_HUB_OFFLINE", False)
            setattr_(constants, "HF_HUB_DISABLE_XET", True)
            setattr_(constants, "HF_HUB_DISABLE_TELEMETRY", True)
            if cache_dir is not None:
                cache_dir = Path(cache_dir)
                setattr_(constants, "HF_HUB_CACHE", str(cache_dir / "hub"))
            for mod_name, mod in list(sys.modules.items()):
                if mod is None:
                    continue
                if mod_name in ("huggingface_hub.utils._git_credential", "huggingface_hub.cli.auth"):
                    if getattr(mod, "ENDPOINT", None) == old_endpoint:
                        setattr_(mod, "ENDPOINT", self.endpoint)
                if cache_dir is not None and mod_name.startswith("lerobot") and hasattr(mod, "HF_LEROBOT_HUB_CACHE"):
                    setattr_(mod, "HF_LEROBOT_HUB_CACHE", cache_dir / "lerobot_hub")
                for value in list(getattr(mod, "__dict__", {}).values()):  # module-level HfApi() copies
                    if isinstance(value, HfApi) and value.endpoint == old_endpoint:
                        setattr_(value, "endpoint", self.endpoint)
            with contextlib.suppress(ImportError):
                from huggingface_hub.utils import _detect_agent
                if getattr(_detect_agent, "_registry", None) is None:
                    setattr_(_detect_agent, "_registry", {"standardEnvVars": [], "harnesses": {}})

            old_factory = _http._GLOBAL_CLIENT_FACTORY
            huggingface_hub.set_client_factory(_client_factory(self.endpoint))
            undo.append(lambda: huggingface_hub.set_client_factory(old_factory))
            yield self
        finally:
            for fn in reversed(undo):
                fn()

    # ------------------------------------------------------------------ inspection (tests)
    def _repo(self, repo_id: str, repo_type: str) -> Repo:
        try:
            return self.repos[(repo_type, repo_id)]
        except KeyError:
            raise KeyError(f"no {repo_type} repo {repo_id!r} on the loopback hub") from None

    def refs(self, repo_id: str, repo_type: str = "model") -> dict:
        """``{"branches": {name: sha}, "tags": {name: sha}}``."""
        with self._lock:
            repo = self._repo(repo_id, repo_type)
            return {"branches": dict(repo.branches), "tags": dict(repo.tags)}

    def files(self, repo_id: str, revision: str = "main", repo_type: str = "model") -> dict[str, bytes]:
        """All files at ``revision`` as ``{path: content}``."""
        with self._lock:
            repo = self._repo(repo_id, repo_type)
            commit = repo.commits[self._resolve(repo, revision)]
            return {p: self.blobs[oid] for p, oid in commit.files.items()}

    def history(self, repo_id: str, revision: str = "main", repo_type: str = "model") -> list[Commit]:
        """Commits reachable from ``revision``, newest first."""
        with self._lock:
            repo = self._repo(repo_id, repo_type)
            return list(self._walk(repo, self._resolve(repo, revision)))

    # ------------------------------------------------------------------ model helpers
    def _resolve(self, repo: Repo, rev: str) -> str:
        if rev in repo.branches:
            return repo.branches[rev]
        if rev.startswith("refs/heads/") and rev[len("refs/heads/"):] in repo.branches:
            return repo.branches[rev[len("refs/heads/"):]]
        if rev in repo.tags:
            return repo.tags[rev]
        if rev.startswith("refs/tags/") and rev[len("refs/tags/"):] in repo.tags:
            return repo.tags[rev[len("refs/tags/"):]]
        if _SHA_RE.match(rev) and rev in repo.commits:
            return rev
        raise HubError(404, f"Invalid rev id: {rev}", "RevisionNotFound")

    def _walk(self, repo: Repo, sha: str | None):
        seen = 0
        while sha is not None and seen <= len(repo.commits):  # bounded even if the chain were corrupt
            commit = repo.commits[sha]
            yield commit
            sha, seen = commit.parent, seen + 1

    def _new_commit(self, repo: Repo, parent: str | None, files: dict, title: str, message: str,
                    author: str) -> Commit:
        self._counter += 1
        date = _now()
        digest = hashlib.sha1(json.dumps([repo.repo_type, repo.repo_id, parent, sorted(files.items()), title,
                                          message, date, self._counter]).encode()).hexdigest()
        commit = Commit(digest, parent, dict(files), title, message, date, author)
        repo.commits[digest] = commit
        return commit

    def _store_blob(self, data: bytes) -> str:
        oid = git_blob_sha(data)
        self.blobs.setdefault(oid, data)
        return oid

    def _commit_url(self, repo: Repo, sha: str) -> str:
        return f"{self.endpoint}/{repo.url_path}/commit/{sha}"

    # ------------------------------------------------------------------ request handling
    def _user(self, headers) -> str | None:
        auth = headers.get("Authorization") or headers.get("authorization") or ""
        if not auth:
            return None
        scheme, _, tok = auth.partition(" ")
        tok = tok.strip()
        if scheme.lower() != "bearer" or not tok or (self.token is not None and tok != self.token):
            raise HubError(401, "Invalid credentials in Authorization header")
        return self.username

    def _need_user(self, user: str | None) -> str:
        if user is None:
            raise HubError(401, "You must be authenticated to access this resource (write operation)")
        return user

    def _get_repo(self, repo_type: str, repo_id: str, user: str | None) -> Repo:
        repo = self.repos.get((repo_type, repo_id))
        if repo is None or (repo.private and user is None):
            raise HubError(404, "Repository not found", "RepoNotFound")
        return repo

    def handle(self, method: str, raw_path: str, query: dict, headers, body: bytes):
        """Route one request. Returns ``(status, headers, body_bytes)``; raises ``HubError``."""
        segs = [unquote(s) for s in raw_path.split("/")[1:]]
        if segs and segs[-1] == "" and len(segs) > 1:
            segs = segs[:-1]
        user = self._user(headers)
        with self._lock:
            if segs[:1] == ["api"]:
                return self._api(method, segs[1:], query, headers, body, user)
            # file resolution: [datasets|spaces/]ns/name/resolve/rev/path...
            rtype, rest = "model", segs
            if segs[:1] in (["datasets"], ["spaces"]) and len(segs) >= 5 and segs[3] == "resolve":
                rtype, rest = _TYPES[segs[0]], segs[1:]
            if len(rest) >= 5 and rest[2] == "resolve" and method in ("GET", "HEAD"):
                repo = self._get_repo(rtype, f"{rest[0]}/{rest[1]}", user)
                return self._resolve_file(repo, rest[3], "/".join(rest[4:]), headers)
        return self._unrouted(method, raw_path)

    def _unrouted(self, method: str, path: str):
        self.unrouted.append((method, path))
        raise HubError(404, f"loopback hub: no route for {method} {path}")

    def _api(self, method, segs, query, headers, body, user):
        if segs == ["whoami-v2"] and method == "GET":
            self._need_user(user)
            return _json({"type": "user", "id": "0" * 24, "name": user, "fullname": user, "email": None,
                          "emailVerified": False, "isPro": False, "orgs": [],
                          "auth": {"type": "access_token",
                                   "accessToken": {"displayName": "loopback", "role": "write"}}})
        if segs == ["validate-yaml"] and method == "POST":
            return _json({"errors": [], "warnings": []})
        if segs == ["agent-harnesses"] and method == "GET":
            return _json({"standardEnvVars": [], "harnesses": {}})
        if segs == ["repos", "create"] and method == "POST":
            return self._create_repo(_body_json(body), self._need_user(user))
        if segs == ["repos", "delete"] and method == "DELETE":
            return self._delete_repo(_body_json(body), self._need_user(user))
        if len(segs) >= 3 and segs[0] in _TYPES:
            repo = self._get_repo(_TYPES[segs[0]], f"{segs[1]}/{segs[2]}", user)
            return self._repo_api(method, repo, segs[3:], query, body, user)
        return self._unrouted(method, "/api/" + "/".join(segs))

    def _repo_api(self, method, repo: Repo, rest, query, body, user):
        op, args = (rest[0], rest[1:]) if rest else ("", [])
        if method == "GET" and op == "":
            return self._info(repo, "main", query)
        if method == "GET" and op == "revision" and args:
            return self._info(repo, "/".join(args), query)
        if method == "GET" and op == "refs" and not args:
            return self._list_refs(repo, query)
        if method == "GET" and op == "tree" and args:
            return self._tree(repo, args[0], "/".join(args[1:]), query)
        if method == "GET" and op == "commits" and args:
            sha = self._resolve(repo, "/".join(args))
            return _json([{"id": c.sha, "title": c.title, "message": c.message, "date": c.date,
                           "authors": [{"user": c.author}]} for c in self._walk(repo, sha)])
        if method == "POST" and op == "preupload" and args:
            self._need_user(user)
            return self._preupload(repo, "/".join(args), query, _body_json(body))
        if method == "POST" and op == "commit" and args:
            return self._commit(repo, "/".join(args), query, body, self._need_user(user))
        if op == "branch" and args and method in ("POST", "DELETE"):
            self._need_user(user)
            return self._branch(method, repo, "/".join(args), _body_json(body) if method == "POST" else {})
        if op == "tag" and args and method in ("POST", "DELETE"):
            self._need_user(user)
            return self._tag(method, repo, "/".join(args), _body_json(body) if method == "POST" else {})
        if op in ("paths-info", "lfs-files", "discussions", "settings", "xet-write-token", "xet-read-token"):
            self.unrouted.append((method, f"/api/{repo.repo_type}s/{repo.repo_id}/{op}"))
            raise HubError(501, f"loopback hub: '{op}' is not implemented")
        return self._unrouted(method, f"/api/{repo.repo_type}s/{repo.repo_id}/{'/'.join(rest)}")

    # ---- repos
    def _create_repo(self, payload: dict, user: str):
        name = payload.get("name")
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._\-]{0,95}", name):
            raise HubError(400, f"Invalid repo name: {name!r}")
        namespace = payload.get("organization") or user
        repo_type = payload.get("type") or "model"
        if repo_type not in _URL_PREFIX:
            raise HubError(400, f"Invalid repo type: {repo_type!r}")
        repo_id = f"{namespace}/{name}"
        existing = self.repos.get((repo_type, repo_id))
        url = f"{self.endpoint}/{_URL_PREFIX[repo_type]}{repo_id}"
        if existing is not None:
            # like the Hub, the 409 body carries the url (create_repo(exist_ok=True) reads it)
            raise HubError(409, f"You already created this {repo_type} repo", extra={"url": url})
        private = bool(payload.get("private")) or payload.get("visibility") == "private"
        repo = Repo(repo_type, repo_id, private, _now())
        oid = self._store_blob(_GITATTRIBUTES)
        commit = self._new_commit(repo, None, {".gitattributes": oid}, "initial commit", "", user)
        repo.branches["main"] = commit.sha
        self.repos[(repo_type, repo_id)] = repo
        return _json({"url": url, "name": repo_id, "id": hashlib.sha1(url.encode()).hexdigest()[:24]})

    def _delete_repo(self, payload: dict, user: str):
        repo_type = payload.get("type") or "model"
        repo_id = f"{payload.get('organization') or user}/{payload.get('name')}"
        if self.repos.pop((repo_type, repo_id), None) is None:
            raise HubError(404, "Repository not found", "RepoNotFound")
        return _json({})

    def _info(self, repo: Repo, rev: str, query: dict):
        commit = repo.commits[self._resolve(repo, rev)]
        blobs = _qbool(query, "blobs")
        siblings = []
        for path, oid in sorted(commit.files.items()):
            sib = {"rfilename": path}
            if blobs:
                sib.update(size=len(self.blobs[oid]), blobId=oid)
            siblings.append(sib)
        info = {"_id": hashlib.sha1(repo.repo_id.encode()).hexdigest()[:24], "id": repo.repo_id,
                "author": repo.repo_id.split("/")[0], "sha": commit.sha, "lastModified": commit.date,
                "createdAt": repo.created_at, "private": repo.private, "gated": False, "disabled": False,
                "downloads": 0, "likes": 0, "tags": [], "siblings": siblings,
                "usedStorage": sum(len(self.blobs[o]) for o in set(commit.files.values()))}
        if repo.repo_type == "model":
            info["modelId"] = repo.repo_id
        return _json(info)

    def _list_refs(self, repo: Repo, query: dict):
        def ref(kind, name, sha):
            return {"name": name, "ref": f"refs/{kind}/{name}", "targetCommit": sha}

        branches = sorted(repo.branches.items(), key=lambda kv: (kv[0] != "main", kv[0]))
        out = {"branches": [ref("heads", n, s) for n, s in branches],
               "tags": [ref("tags", n, s) for n, s in sorted(repo.tags.items())], "converts": []}
        if _qbool(query, "include_prs"):
            out["pullRequests"] = []
        return _json(out)

    # ---- refs
    def _branch(self, method: str, repo: Repo, name: str, payload: dict):
        if method == "DELETE":
            if name not in repo.branches:
                raise HubError(404, f"Invalid rev id: {name}", "RevisionNotFound")
            if name == "main":
                raise HubError(403, "Cannot delete the default branch")
            del repo.branches[name]
            return _json({})
        if not _BRANCH_RE.match(name):
            raise HubError(400, f"Invalid reference for a branch: {name}")
        if name in repo.branches:
            raise HubError(409, f"Reference already exists: refs/heads/{name}")
        start = payload.get("startingPoint")
        sha = self._resolve(repo, start if start is not None else "main")
        if payload.get("emptyBranch"):
            sha = self._new_commit(repo, None, {}, "initial commit", "", self.username).sha
        repo.branches[name] = sha
        return _json({})

    def _tag(self, method: str, repo: Repo, arg: str, payload: dict):
        if method == "DELETE":
            if arg not in repo.tags:
                raise HubError(404, f"Invalid rev id: {arg}", "RevisionNotFound")
            del repo.tags[arg]
            return _json({})
        tag = payload.get("tag")
        if not isinstance(tag, str) or not _BRANCH_RE.match(tag):
            raise HubError(400, f"Invalid tag name: {tag!r}")
        sha = self._resolve(repo, arg)
        if tag in repo.tags:
            raise HubError(409, f"Tag already exists: refs/tags/{tag}")
        repo.tags[tag] = sha
        return _json({})

    # ---- files
    def _tree(self, repo: Repo, rev: str, path: str, query: dict):
        commit = repo.commits[self._resolve(repo, rev)]
        recursive = _qbool(query, "recursive")
        prefix = path.strip("/")
        base = prefix + "/" if prefix else ""
        dirs: dict[str, list] = {}
        files = []
        for p, oid in sorted(commit.files.items()):
            if not p.startswith(base):
                continue
            parts = p[len(base):].split("/")
            for i in range(1, len(parts)):
                dirs.setdefault(base + "/".join(parts[:i]), []).append(f"{p} {oid}")
            if recursive or len(parts) == 1:
                files.append({"type": "file", "oid": oid, "size": len(self.blobs[oid]), "path": p})
        if prefix and not files and not dirs:
            raise HubError(404, f"Entry not found: {prefix}", "EntryNotFound",
                           headers={"X-Repo-Commit": commit.sha})
        entries = [{"type": "directory", "oid": hashlib.sha1("\n".join(v).encode()).hexdigest(), "size": 0,
                    "path": d} for d, v in sorted(dirs.items()) if recursive or "/" not in d[len(base):]]
        entries += files
        page = self.tree_page_size if not _qbool(query, "expand") else min(50, self.tree_page_size)
        try:
            start = max(0, int(query.get("cursor", ["0"])[0]))
        except ValueError:
            raise HubError(400, "Invalid cursor") from None
        headers = {}
        if start + page < len(entries):
            q = {k: v[0] for k, v in query.items()}
            q["cursor"] = str(start + page)
            url = f"{self.endpoint}/api/{repo.repo_type}s/{repo.repo_id}/tree/{quote(rev, safe='')}"
            if prefix:
                url += "/" + quote(prefix, safe="")
            headers["Link"] = f'<{url}?{urlencode(q)}>; rel="next"'
        status, h, data = _json(entries[start:start + page])
        h.update(headers)
        return status, h, data

    def _resolve_file(self, repo: Repo, rev: str, path: str, headers):
        sha = self._resolve(repo, rev)
        oid = repo.commits[sha].files.get(path)
        if oid is None:
            raise HubError(404, f"Entry not found: {path}", "EntryNotFound", headers={"X-Repo-Commit": sha})
        data = self.blobs[oid]
        out = {"X-Repo-Commit": sha, "ETag": f'"{oid}"', "Accept-Ranges": "bytes",
               "Content-Type": "application/octet-stream"}
        rng = headers.get("Range")
        if rng:
            m = re.fullmatch(r"bytes=(\d*)-(\d*)", rng.strip())
            if not m or (m.group(1) == "" and m.group(2) == ""):
                raise HubError(416, f"Invalid range: {rng}", headers={"Content-Range": f"bytes */{len(data)}"})
            if m.group(1) == "":
                start, end = max(0, len(data) - int(m.group(2))), len(data) - 1
            else:
                start = int(m.group(1))
                end = min(int(m.group(2)), len(data) - 1) if m.group(2) else len(data) - 1
            if start >= len(data) or start > end:
                raise HubError(416, f"Range not satisfiable: {rng}", headers={"Content-Range": f"bytes */{len(data)}"})
            out["Content-Range"] = f"bytes {start}-{end}/{len(data)}"
            return 206, out, data[start:end + 1]
        return 200, out, data

    # ---- uploads
    def _writable_branch(self, repo: Repo, rev: str) -> str | None:
        """Head sha of branch ``rev`` (``None`` if it will be created); errors like the Hub otherwise."""
        name = rev[len("refs/heads/"):] if rev.startswith("refs/heads/") else rev
        if name in repo.branches:
            return repo.branches[name]
        if name in repo.tags or (_SHA_RE.match(name) and name in repo.commits) or rev.startswith("refs/"):
            raise HubError(400, f"Invalid rev id: {rev} is not a branch (commits go to branches only)")
        if self.create_branch_on_commit and _BRANCH_RE.match(name):
            return None
        raise HubError(404, f"Invalid rev id: {rev}", "RevisionNotFound")

    def _preupload(self, repo: Repo, rev: str, query: dict, payload: dict):
        if _qbool(query, "create_pr"):
            raise HubError(501, "loopback hub: create_pr is not implemented")
        head = self._writable_branch(repo, rev)
        current = repo.commits[head].files if head else repo.commits[repo.branches["main"]].files
        files = payload.get("files")
        if not isinstance(files, list):
            raise HubError(400, "preupload: 'files' must be a list")
        out = []
        for f in files:
            path = _check_path(f.get("path") if isinstance(f, dict) else None)
            out.append({"path": path, "uploadMode": "regular", "shouldIgnore": False, "oid": current.get(path)})
        return _json({"files": out, "commitOid": head})

    def _commit(self, repo: Repo, rev: str, query: dict, body: bytes, user: str):
        if _qbool(query, "create_pr"):
            raise HubError(501, "loopback hub: create_pr is not implemented")
        name = rev[len("refs/heads/"):] if rev.startswith("refs/heads/") else rev
        head = self._writable_branch(repo, rev)
        lines = [ln for ln in body.split(b"\n") if ln.strip()]
        if not lines:
            raise HubError(400, "commit: empty payload")
        try:
            items = [json.loads(ln) for ln in lines]
        except ValueError as e:
            raise HubError(400, f"commit: invalid NDJSON ({e})") from None
        if not isinstance(items[0], dict) or items[0].get("key") != "header":
            raise HubError(400, "commit: the first line must be the header")
        header = items[0].get("value") or {}
        title = header.get("summary")
        if not isinstance(title, str) or not title.strip():
            raise HubError(400, "commit: 'summary' is required")
        parent_req = header.get("parentCommit")
        base_sha = head if head is not None else repo.branches["main"]
        if parent_req is not None and parent_req != base_sha:
            raise HubError(412, f"A commit has happened since. Please refresh and try again. (parent {parent_req} "
                                f"is not the head {base_sha} of {name})")
        files = dict(repo.commits[base_sha].files)  # copy-on-write
        new_blobs = []
        for item in items[1:]:
            key, value = (item.get("key"), item.get("value") or {}) if isinstance(item, dict) else (None, {})
            if key == "file":
                path = _check_path(value.get("path"))
                content = value.get("content", "")
                if value.get("encoding", "base64") == "base64":
                    try:
                        data = base64.b64decode(content, validate=True)
                    except ValueError:
                        raise HubError(400, f"commit: invalid base64 for {path}") from None
                else:
                    data = str(content).encode()
                new_blobs.append(data)
                files[path] = git_blob_sha(data)
            elif key == "deletedFile":
                path = _check_path(value.get("path"))
                if files.pop(path, None) is None:
                    raise HubError(404, f"A file with this name doesn't exist: {path}", "EntryNotFound")
            elif key == "deletedFolder":
                folder = _check_path(str(value.get("path", "")).rstrip("/")) + "/"
                doomed = [p for p in files if p.startswith(folder)]
                if not doomed:
                    raise HubError(404, f"A folder with this name doesn't exist: {folder}", "EntryNotFound")
                for p in doomed:
                    del files[p]
            elif key in ("lfsFile", "xetFile"):
                raise HubError(400, f"loopback hub: {key} ops are not supported (preupload only answers 'regular')")
            else:
                raise HubError(400, f"commit: unknown operation key {key!r}")
        for data in new_blobs:
            self._store_blob(data)
        commit = self._new_commit(repo, base_sha, files, title, header.get("description") or "", user)
        repo.branches[name] = commit.sha
        return _json({"success": True, "commitOid": commit.sha, "commitUrl": self._commit_url(repo, commit.sha),
                      "hookOutput": "", "pullRequestUrl": None})


# ---------------------------------------------------------------------- HTTP plumbing
def _json(obj, status: int = 200):
    return status, {"Content-Type": "application/json; charset=utf-8"}, json.dumps(obj).encode()


def _body_json(body: bytes) -> dict:
    if not body:
        return {}
    try:
        out = json.loads(body)
    except ValueError:
        raise HubError(400, "Invalid JSON body") from None
    if not isinstance(out, dict):
        raise HubError(400, "JSON body must be an object")
    return out


def _qbool(query: dict, name: str) -> bool:
    return (query.get(name) or ["0"])[0].lower() in ("1", "true", "yes")


def _check_path(path) -> str:
    if not isinstance(path, str) or not path or path.startswith("/") or path.endswith("/") \
            or any(part in ("", ".", "..") for part in path.split("/")) or "\\" in path or "\0" in path:
        raise HubError(400, f"Invalid path in repo: {path!r}")
    return path


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server_version = "LoopbackHub/1.0"
    hub: LoopbackHub  # set on a per-server subclass
    timeout = 30.0  # socket timeout: idle keep-alive or stalled clients free the thread

    def log_message(self, format, *args):  # noqa: A002 - silence the default stderr log
        pass

    def do_GET(self):
        self._dispatch("GET")

    def do_HEAD(self):
        self._dispatch("HEAD")

    def do_POST(self):
        self._dispatch("POST")

    def do_PUT(self):
        self._dispatch("PUT")

    def do_DELETE(self):
        self._dispatch("DELETE")

    def _read_body(self) -> bytes:
        limit = self.hub.max_body_bytes
        if "chunked" in (self.headers.get("Transfer-Encoding") or "").lower():
            chunks, total = [], 0
            while True:  # bounded: every iteration consumes bytes and total is capped
                line = self.rfile.readline(1024)
                if not line.endswith(b"\n"):
                    raise HubError(400, "Malformed chunked body")
                size = int(line.split(b";")[0].strip() or b"0", 16)
                if size == 0:
                    while self.rfile.readline(1024) not in (b"\r\n", b"\n", b""):
                        pass
                    break
                total += size
                if total > limit:
                    raise HubError(413, f"Request body over {limit} bytes")
                chunks.append(self.rfile.read(size))
                self.rfile.readline(8)
            return b"".join(chunks)
        length = int(self.headers.get("Content-Length") or 0)
        if length < 0 or length > limit:
            raise HubError(413, f"Request body over {limit} bytes")
        return self.rfile.read(length) if length else b""

    def _dispatch(self, method: str) -> None:
        hub = self.hub
        raw_path, _, qs = self.path.partition("?")
        status, headers, data = 500, {}, b""
        try:
            try:
                body = self._read_body()
            except HubError:
                self.close_connection = True
                raise
            except ValueError:
                self.close_connection = True
                raise HubError(400, "Malformed request body") from None
            fault = hub._take_fault(method, raw_path)
            if fault is not None and fault.get("drop"):
                hub.requests.append((method, self.path, "dropped"))
                self.close_connection = True
                return
            if fault is not None:
                raise HubError(fault["status"], f"injected failure ({fault['status']})", headers=fault["headers"])
            status, headers, data = hub.handle(method, raw_path, parse_qs(qs, keep_blank_values=True),
                                               self.headers, body)
        except HubError as e:
            status, headers, data = _json({**e.extra, "error": e.message}, e.status)
            headers.update(e.headers)
            headers["X-Error-Message"] = e.message.encode("ascii", "replace").decode()
            if e.code:
                headers["X-Error-Code"] = e.code
        except Exception:  # a server bug: answer 500 and keep the traceback for the test to show
            tb = traceback.format_exc()
            hub.errors.append(tb)
            status, headers, data = _json({"error": "loopback hub internal error", "traceback": tb}, 500)
        hub.requests.append((method, self.path, status))
        try:
            self.send_response(status)
            for k, v in headers.items():
                self.send_header(k, v)
            self.send_header("Content-Length", str(len(data)))
            if self.close_connection:
                self.send_header("Connection", "close")
            self.end_headers()
            if method != "HEAD" and data:
                self.wfile.write(data)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True


# ---------------------------------------------------------------------- pytest fixture
try:
    import pytest
except ImportError:  # usable without pytest
    pytest = None

if pytest is not None:

    @pytest.fixture
    def hub_server(tmp_path_factory):
        """A running ``LoopbackHub`` with this process's ``huggingface_hub``/LeRobot pointed at it.

        Fresh per test. Caches go to a temp dir. ``hub_server.endpoint``, ``.token``,
        ``.subprocess_env(hf_home=...)`` for child processes; ``.refs/.files/.history/.requests``
        to inspect. Fails the test if the server hit an internal error.
        """
        cache = tmp_path_factory.mktemp("hf_home")
        with LoopbackHub() as hub, hub.patch_client(cache_dir=cache):
            yield hub
        if hub.errors:
            pytest.fail("loopback hub internal error(s):\n" + "\n".join(hub.errors))
