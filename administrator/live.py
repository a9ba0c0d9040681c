"""The live view: a small web page the administrator serves while a run goes on.

What the page shows (``live_page.html``, one self-contained file: the lab's network may be
closed, so nothing is fetched from elsewhere): the overhead view (the camera's frame with its
overlays, and a schematic of the arena with ids, headings, the anchor and any virtual agents),
every robot's panorama, live P, M, O and collision plots, the health of every robot's worker
and of every host, a stop-all button, and a click on the schematic moves the anchor.

Over the run it also keeps what the page draws over time (:class:`LiveState`): every robot's
trail, marks for the robots not followed (worker lost, link down, not seen), the flock's phase
(apart from the run's state), the capture -> command latency per second, and shows the
achieved frame rate beside the designed one, the skipped frames and the run's health
(:class:`FrameRate`, :func:`run_health`); the schematic has the arena's walls and a scale bar.

The administrator's loop never waits on the page: it hands a small snapshot to
:class:`LiveState` (a lock held for a dict assignment) at most ``update_hz`` times per second,
and the server's threads turn that into JSON when a browser asks. Requests from the page go the
other way through the same object: ``stop_requested`` (an ``Event`` the loop polls at each
frame) and ``anchor_request``.

Who may use it:

- the server binds ``127.0.0.1`` by default, and then checks the ``Host`` header so a page
  on some other site cannot reach it through DNS rebinding;
- any other address needs a token (``token_file``; :func:`fleet_token` derives one from the
  fleet's administrator key, so whoever holds the fleet's credentials can open the page):
  the page is opened once as ``/?token=...``, which sets an HttpOnly, SameSite=Strict cookie;
- the two actions are POSTs that must carry an ``X-Visflock`` header: a cross-site form or
  image cannot set one, and a cross-site script that tries needs a CORS preflight this server
  never grants.
"""

from __future__ import annotations

import hashlib
import hmac
import http.server
import ipaddress
import json
import math
import os
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np

from shared.bolt import TIME_UNIT_S
from shared.config import setting, validate
from shared.errors import ConfigError
from shared.health import lost_reason, rate_reason, skipped_reason, tracked_reason
from shared.metrics import PhaseRule, classify, collision_agents, milling, polarization
from shared.priority import background_thread

ACTION_HEADER = "X-Visflock"
COOKIE = "visflock_live"
MAX_BODY = 4096

TRAIL_S = 5.0  # seconds of the run's clock a robot's trail covers
TRAIL_POINTS = 250  # and at most this many points of it, whatever the update rate
PHASE_WINDOW_S = 10.0  # the flock-phase label classifies the last this many seconds of P, M
LATENCY_BINS = 300  # seconds of the latency plot kept (one p50/p99 bin per second of the run's clock)
WORKER_GONE = {"lost", "gone", "absent"}  # a worker's state (the control plane's) that counts as lost
LINK_DOWN = {"down", "unresponsive", "closed"}  # a robot link's state (the worker's telemetry)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class LiveSettings:
    """``[live]``: the live view.

    ``enabled``; ``host``, ``port`` (0: a free port; the address is written to the run folder,
    ``live.json``); ``token_file``: a file holding the access token, required unless ``host``
    is a loopback address; ``update_hz``: how often the loop hands the page a new snapshot
    (scene frames in between are not shown); ``history_points``: the length of the plots;
    ``view_every_s``: the least wall time between two JPEG encodings of the camera view.
    """

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = setting(0, lo=0, hi=65535)
    token_file: str = ""
    update_hz: float = setting(10.0, lo=0.1, hi=100.0)
    history_points: int = setting(2400, lo=10, hi=1_000_000)
    view_every_s: float = setting(0.5, lo=0.05, hi=60.0)

    def __post_init__(self) -> None:
        validate(self, "live.")
        if not self.host:
            raise ConfigError("live.host: empty")
        if self.enabled and not _is_loopback(self.host) and not self.token_file:
            raise ConfigError(
                f"live.host = {self.host!r}: not a loopback address, so live.token_file "
                "(the fleet's credentials: `flock deploy live-token`) is required"
            )

    def token(self) -> str | None:
        """The access token (``None`` when none is configured)."""
        if not self.token_file:
            return None
        try:
            token = Path(self.token_file).read_text(encoding="utf-8").strip()
        except OSError as exc:
            raise ConfigError(f"live.token_file = {self.token_file!r}: cannot read it ({exc.strerror})") from None
        if len(token) < 16:
            raise ConfigError(f"live.token_file = {self.token_file!r}: the token is shorter than 16 characters")
        return token


def fleet_token(admin_secret_key: bytes) -> str:
    """The live view's token for a fleet: derived from the administrator's CURVE secret key,
    so it changes whenever the fleet's keys are made again (64 hex digits)."""
    return hmac.new(admin_secret_key, b"visflock live view", hashlib.sha256).hexdigest()


class LiveState:
    """What the page shows, handed over by the loop (see the module docstring).

    ``info``: what does not change during the run (robots, arena size in metres, camera
    size); ``update`` takes one snapshot (a JSON-ready dict), appends its ``metrics`` to the
    plots' history and derives from it what the page draws over time (every time in seconds
    of the run's clock, :mod:`deploy.run.clock`):

    - ``trails``: robot id -> ``[[t_s, x_m, y_m], ...]``, its seen positions of the last
      ``trail_s`` (:data:`TRAIL_S`) seconds (at most :data:`TRAIL_POINTS`), oldest first;
    - ``lost``: one ``{"id", "kind", "x_m", "y_m", "since_s"}`` per robot not followed now, at
      its last seen position (``None`` when it was never seen): ``kind`` ``worker`` (its worker
      lost, gone or absent), ``link`` (its robot link down) or ``unseen`` (vision does not see it);
    - ``flock_phase``: ``{"label", "P_mean", "M_mean", "window_s"}``, the phase
      (:func:`shared.metrics.classify`) of the last :data:`PHASE_WINDOW_S` seconds of P, M;
      ``label`` ``None`` until two samples are in. Apart from ``phase``, the run's own state;
    - ``latency_history``: ``[[t_s, p50_ms, p99_ms, n], ...]``, capture -> command latency per
      second of the run's clock, the last :data:`LATENCY_BINS` seconds: every acted frame's
      (:meth:`add_latencies`), or, from a loop that does not report them, the health table's
      ``latency_ms`` sampled at each update.

    The snapshot's own ``rate`` (:meth:`FrameRate.figures`) and ``run_health``
    (:func:`run_health`) are passed through."""

    def __init__(self, info: dict, history_points: int) -> None:
        self._lock = threading.Lock()
        self.info = dict(info)
        self._snapshot: dict = {"frame": -1}
        self._history: deque = deque(maxlen=history_points)
        self._view: bytes | None = None
        self._view_at = 0.0
        self.phase = "starting"
        self.stop_requested = threading.Event()
        self.stop_source = ""
        self._anchor: tuple[float, float] | None = None
        self.anchor_moves = 0
        self._trails: dict[int, deque] = {}
        self._last_seen: dict[int, tuple[float, float, float]] = {}
        self._lost_since: dict[tuple[int, str], float] = {}
        self._latency: deque = deque(maxlen=LATENCY_BINS)
        self._latency_bin: tuple[int, list[float]] | None = None  # (second, samples ms) being filled
        self._latency_fed = False  # the loop reports every frame's latencies (add_latencies)

    def update(self, snapshot: dict) -> None:
        m = snapshot.get("metrics")
        if m is not None:
            with self._lock:
                self._history.append([snapshot["scene_s"], m["P"], m["M"], m["O"], m["collisions"]])
        # outside the lock: only this (the loop's) thread changes what these read, and the
        # page's threads never wait on it (about 0.2 ms an update with 12 robots)
        t = float(snapshot.get("scene_s", 0.0))
        robots, health = snapshot.get("robots", []), snapshot.get("health") or {}
        derived = {
            "trails": self._trail(t, robots),
            "lost": self._lost(t, robots, health),
            "flock_phase": self._flock_phase(t),
            "latency_history": self._latency_of(t, robots, health),
            "trail_s": TRAIL_S,
        }
        with self._lock:
            self._snapshot = {**snapshot, **derived}

    def _trail(self, t: float, robots: list[dict]) -> dict[str, list]:
        for r in robots:
            if r["x_m"] is None or r["y_m"] is None:
                continue
            trail = self._trails.setdefault(r["id"], deque(maxlen=TRAIL_POINTS))
            if trail and t < trail[-1][0]:
                trail.clear()  # the clock went back: a new run on the same page
            trail.append([round(t, 3), r["x_m"], r["y_m"]])
            self._last_seen[r["id"]] = (t, r["x_m"], r["y_m"])
        for trail in self._trails.values():
            while trail and t - trail[0][0] > TRAIL_S:
                trail.popleft()
        return {str(k): list(v) for k, v in self._trails.items() if v}

    def _lost(self, t: float, robots: list[dict], health: dict) -> list[dict]:
        rows = {w.get("robot"): w for w in health.get("robots", [])}
        out = []
        for r in robots:
            w = rows.get(r["id"], {})
            if r.get("status") in WORKER_GONE or w.get("state") in WORKER_GONE:
                kind = "worker"
            elif w.get("link") in LINK_DOWN:
                kind = "link"
            elif r["x_m"] is None:
                kind = "unseen"
            else:
                for key in [k for k in self._lost_since if k[0] == r["id"]]:
                    del self._lost_since[key]
                continue
            since = self._lost_since.setdefault((r["id"], kind), t)
            last = self._last_seen.get(r["id"])
            x, y = (r["x_m"], r["y_m"]) if r["x_m"] is not None else (last[1:] if last else (None, None))
            out.append({"id": r["id"], "kind": kind, "x_m": x, "y_m": y, "since_s": round(since, 3)})
        return out

    def _flock_phase(self, t: float) -> dict:
        rows = [h for h in self._history if t - h[0] <= PHASE_WINDOW_S and h[1] is not None and h[2] is not None]
        out: dict = {"label": None, "P_mean": None, "M_mean": None, "window_s": PHASE_WINDOW_S}
        if len(rows) < 2:
            return out
        span_s = rows[-1][0] - rows[0][0]
        dt_tu = max(span_s / (len(rows) - 1), 1e-6) / TIME_UNIT_S
        res = classify(np.array([h[1] for h in rows]), np.array([h[2] for h in rows]), dt_tu, PhaseRule())
        return {"label": res.phase, "P_mean": _finite(res.P), "M_mean": _finite(res.M), "window_s": PHASE_WINDOW_S}

    def add_latencies(self, t_s: float, samples_ms) -> None:
        """The capture -> command latencies (ms) of the robots that acted on the frame at run
        time ``t_s``: the plot's bins then hold every frame's, not one sample per page update.
        From the loop's thread, as :meth:`update`."""
        self._latency_fed = True
        self._bin_latency(float(t_s), [float(x) for x in samples_ms])

    def _latency_of(self, t: float, robots: list[dict], health: dict) -> list[list]:
        if not self._latency_fed:
            followed = {r["id"] for r in robots if r.get("status") not in WORKER_GONE}
            samples = [
                float(w["latency_ms"])
                for w in health.get("robots", [])
                if w.get("latency_ms") is not None and w.get("robot") in followed and w.get("state") not in WORKER_GONE
            ]
            self._bin_latency(t, samples)
        return list(self._latency)

    def _bin_latency(self, t: float, samples: list[float]) -> None:
        second = math.floor(t)
        if self._latency_bin is not None and self._latency_bin[0] != second:
            done, values = self._latency_bin
            if values:
                v = np.asarray(values)
                self._latency.append(
                    [done, round(float(np.percentile(v, 50)), 3), round(float(np.percentile(v, 99)), 3), v.size]
                )
            self._latency_bin = None
        if self._latency_bin is None:
            self._latency_bin = (second, [])
        self._latency_bin[1].extend(samples)

    def update_health(self, health: dict) -> None:
        """Replace the newest snapshot's health table (after the last frame)."""
        with self._lock:
            self._snapshot = {**self._snapshot, "health": health}

    def update_run_health(self, rate: dict, run_health: dict) -> None:
        """Replace the newest snapshot's ``rate`` and ``run_health`` (after the last frame)."""
        with self._lock:
            self._snapshot = {**self._snapshot, "rate": rate, "run_health": run_health}

    def set_view(self, jpeg: bytes) -> None:
        with self._lock:
            self._view = jpeg
            self._view_at = time.monotonic()

    def view_age_s(self) -> float:
        return time.monotonic() - self._view_at if self._view is not None else math.inf

    def view(self) -> bytes | None:
        with self._lock:
            return self._view

    def state_json(self, since: float | None) -> bytes:
        """The page's poll: the newest snapshot, the history after scene time ``since``
        (everything when ``None``), the phase and what the page asked for."""
        with self._lock:
            snap = self._snapshot
            hist = list(self._history) if since is None else [h for h in self._history if h[0] > since]
            anchor = self._anchor
        body = {
            "info": self.info,
            "phase": self.phase,
            "stop_requested": self.stop_requested.is_set(),
            "stop_source": self.stop_source,
            "anchor_request": anchor,
            "anchor_moves": self.anchor_moves,
            "history": hist,
            **snap,
        }
        return json.dumps(body, allow_nan=False, default=_json_default).encode()

    def request_stop(self, source: str) -> None:
        if not self.stop_requested.is_set():
            self.stop_source = source
        self.stop_requested.set()

    def request_anchor(self, xy_m: tuple[float, float] | None) -> None:
        with self._lock:
            self._anchor = xy_m
            self.anchor_moves += 1

    @property
    def anchor_request(self) -> tuple[float, float] | None:
        """Where the page put the anchor (arena metres), or ``None`` (the run's own anchor)."""
        with self._lock:
            return self._anchor


def _json_default(x: Any) -> Any:
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON: {type(x).__name__}")


def _finite(x: float | None, digits: int = 4) -> float | None:
    """A JSON-safe float (NaN and infinities become ``None``)."""
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits)


def page_html() -> bytes:
    return resources.files("administrator").joinpath("live_page.html").read_bytes()


class _LiveHTTPServer(http.server.ThreadingHTTPServer):
    """A client that hangs up mid-answer (a closed tab, a port scanner, a flood) is routine, not
    an error: counted in ``clients_gone``, not printed as a traceback into the run's log."""

    clients_gone = 0

    def handle_error(self, request, client_address) -> None:
        if isinstance(sys.exc_info()[1], (ConnectionError, TimeoutError)):
            self.clients_gone += 1
            return
        super().handle_error(request, client_address)


class _Handler(http.server.BaseHTTPRequestHandler):
    server_version = "visflock-live"
    protocol_version = "HTTP/1.1"
    live: LiveServer  # set on the subclass made per server

    def log_message(self, format: str, *args: Any) -> None:  # the run's own log records what matters
        pass

    # -- checks ------------------------------------------------------------------------------

    def _host_ok(self) -> bool:
        if self.live.token is not None:
            return True  # a wider bind is guarded by the token instead
        host = (self.headers.get("Host") or "").strip()
        port = self.live.port
        return host in {f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"}

    def _authorised(self, query: dict) -> tuple[bool, str | None]:
        """Whether the request may proceed, and a token to set as the cookie (the first visit
        with ``?token=``)."""
        token = self.live.token
        if token is None:
            return True, None
        offered = []
        auth = self.headers.get("Authorization") or ""
        if auth.startswith("Bearer "):
            offered.append(auth[7:].strip())
        for part in (self.headers.get("Cookie") or "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == COOKIE:
                offered.append(value)
        from_query = query.get("token", [None])[0]
        if from_query:
            offered.append(from_query)
        ok = any(hmac.compare_digest(o.encode(), token.encode()) for o in offered)
        return ok, (from_query if ok and from_query else None)

    def _send(self, code: int, body: bytes, ctype: str, headers: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header(
            "Content-Security-Policy",
            "default-src 'self'; style-src 'self' 'unsafe-inline'; "
            "script-src 'self' 'unsafe-inline'; img-src 'self' blob:",
        )
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _error(self, code: int, why: str) -> None:
        self._send(code, json.dumps({"error": why}).encode(), "application/json")

    def _gate(self) -> tuple[bool, dict, str | None]:
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        if not self._host_ok():
            self._error(403, "unexpected Host header")
            return False, query, None
        ok, cookie = self._authorised(query)
        if not ok:
            self._error(401, "token required")
            return False, query, None
        return True, query, cookie

    # -- routes ------------------------------------------------------------------------------

    def do_GET(self) -> None:
        ok, query, cookie = self._gate()
        if not ok:
            return
        path = urlsplit(self.path).path
        live = self.live
        if path == "/":
            headers = {}
            if cookie is not None:
                headers["Set-Cookie"] = f"{COOKIE}={cookie}; HttpOnly; SameSite=Strict; Path=/"
            self._send(200, page_html(), "text/html; charset=utf-8", headers)
        elif path == "/state.json":
            since = query.get("since", [None])[0]
            try:
                since_s = None if since is None else float(since)
            except ValueError:
                self._error(400, "since: not a number")
                return
            self._send(200, live.state.state_json(since_s), "application/json")
        elif path == "/favicon.ico":
            self._send(204, b"", "image/x-icon")
        elif path == "/view.jpg":
            jpeg = live.state.view()
            if jpeg is None:
                self._error(404, "no camera view yet")
            else:
                self._send(200, jpeg, "image/jpeg")
        else:
            self._error(404, "not found")

    def do_POST(self) -> None:
        ok, _query, _cookie = self._gate()
        if not ok:
            return
        if self.headers.get(ACTION_HEADER) is None:
            self._error(403, f"missing {ACTION_HEADER} header")
            return
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            length = -1
        if not 0 <= length <= MAX_BODY:
            self._error(413, f"body larger than {MAX_BODY} bytes")
            return
        raw = self.rfile.read(length) if length else b""
        try:
            body = json.loads(raw) if raw else {}
        except (json.JSONDecodeError, UnicodeDecodeError):
            self._error(400, "body: not JSON")
            return
        if not isinstance(body, dict):
            self._error(400, "body: not a JSON object")
            return
        path = urlsplit(self.path).path
        if path == "/stop":
            self.live.stop_all(f"stop-all (live view, {self.client_address[0]})")
            self._send(200, b'{"stopping": true}', "application/json")
        elif path == "/anchor":
            self._anchor(body)
        else:
            self._error(404, "not found")

    def _anchor(self, body: dict) -> None:
        live = self.live
        if not live.state.info.get("anchor"):
            self._error(409, "this run has no anchor to move")
            return
        if body.get("reset"):
            live.state.request_anchor(None)
            self._send(200, b'{"anchor": null}', "application/json")
            return
        x, y = body.get("x_m"), body.get("y_m")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in (x, y)):
            self._error(400, "x_m, y_m: two finite numbers expected")
            return
        (x0, y0), (x1, y1) = live.state.info["arena_m"]
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            self._error(400, f"({x:g}, {y:g}) m: outside the arena")
            return
        live.state.request_anchor((float(x), float(y)))
        self._send(200, json.dumps({"anchor": [x, y]}).encode(), "application/json")


class LiveServer:
    """The live view's HTTP server on its own threads; a context manager.

    ``stop_all``: called (on a server thread) when the page's stop-all button is pressed; it
    must only set a flag (the loop does the stopping)."""

    def __init__(self, settings: LiveSettings, state: LiveState, stop_all: Callable[[str], None]) -> None:
        self.settings = settings
        self.state = state
        self._stop_all = stop_all
        self.token = settings.token()
        self._httpd: http.server.ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self._httpd.server_address[1] if self._httpd is not None else 0

    @property
    def url(self) -> str:
        host = self.settings.host
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{self.port}/"

    def stop_all(self, source: str) -> None:
        self.state.request_stop(source)
        self._stop_all(source)

    def __enter__(self) -> LiveServer:
        handler = type("LiveHandler", (_Handler,), {"live": self})
        cls = _LiveHTTPServer
        if ":" in self.settings.host:
            cls = type("LiveHTTPServer6", (_LiveHTTPServer,), {"address_family": socket.AF_INET6})
        try:
            self._httpd = cls((self.settings.host, self.settings.port), handler)
        except OSError as exc:
            raise ConfigError(
                f"live.host/live.port = {self.settings.host}:{self.settings.port}: cannot listen ({exc.strerror})"
            ) from None
        self._httpd.daemon_threads = True
        # a browser tab left open must not keep the process alive: every handler is a daemon
        # thread, and a request that stalls is cut after a few seconds
        self._httpd.timeout = 5.0
        self._thread = threading.Thread(target=self._serve, name="live-view", daemon=True)
        self._thread.start()
        return self

    def _serve(self) -> None:
        background_thread()  # the request threads inherit this thread's policy: never above the loop's
        self._httpd.serve_forever(poll_interval=0.1)

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._httpd is None:
            return
        self._httpd.shutdown()  # returns within one poll interval
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join(2.0)
        self._httpd = None


def snapshot(
    frame: int,
    scene_s: float,
    wall_s: float,
    robots: list[dict],
    anchor_m,
    virtual_m,
    panoramas: dict[int, dict],
    metrics: dict,
    health: dict,
    rate: dict | None = None,
    run_health: dict | None = None,
) -> dict:
    """One snapshot for :meth:`LiveState.update` from the loop's numbers, JSON-safe.

    ``robots``: one dict per robot (``id``, ``x_m``, ``y_m``, ``heading_rad`` (``None`` when
    not seen), ``status``); ``anchor_m``: ``(2,)`` or ``None``; ``virtual_m``: ``(V, 2)`` or
    ``None``; ``panoramas``: robot id -> ``{"edges": (K, 2) rad, "anchor": (2,) rad or None}``;
    ``metrics``: ``P``, ``M``, ``O``, ``collisions``; ``rate``: :meth:`FrameRate.figures`;
    ``run_health``: :func:`run_health` (both ``None`` when the feed does not know them)."""
    return {
        "rate": rate,
        "run_health": run_health,
        "frame": int(frame),
        "scene_s": round(float(scene_s), 4),
        "wall_s": round(float(wall_s), 3),
        "robots": [
            {
                "id": int(r["id"]),
                "x_m": _finite(r["x_m"]),
                "y_m": _finite(r["y_m"]),
                "heading_rad": _finite(r["heading_rad"]),
                "status": r.get("status", ""),
            }
            for r in robots
        ],
        "anchor_m": None if anchor_m is None else [_finite(anchor_m[0]), _finite(anchor_m[1])],
        "virtual_m": None if virtual_m is None else [[_finite(x, 3), _finite(y, 3)] for x, y in virtual_m],
        "panoramas": {
            str(k): {
                "edges": [[_finite(a), _finite(b)] for a, b in v["edges"]],
                "anchor": None if v.get("anchor") is None else [_finite(v["anchor"][0]), _finite(v["anchor"][1])],
            }
            for k, v in panoramas.items()
        },
        "metrics": {
            k: _finite(metrics[k]) if metrics.get(k) is not None else 0.0 for k in ("P", "M", "O", "collisions")
        },
        "health": health,
    }


def frame_metrics(xy_m, heading_rad, edges: list, radius_m: float) -> dict:
    """The live plots' numbers for one frame: ``P``, ``M`` of the ``(N, 2)`` positions and
    ``(N,)`` headings (``None`` with fewer than two robots), ``O`` the mean coverage of the
    panoramas' ``(K, 2)`` edge lists, ``collisions`` the share of robots touching another
    (centres closer than ``2 radius_m`` plus 1 mm, as ``summary.json`` counts them)."""
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    h = np.asarray(heading_rad, dtype=float)
    n = len(h)
    cov = [float(np.clip((np.asarray(e).reshape(-1, 2) @ [-1.0, 1.0]).sum() / (2 * math.pi), 0, 1)) for e in edges]
    contact = 1.0 + 0.001 / (2 * radius_m)
    return {
        "P": float(polarization(h)) if n > 1 else None,
        "M": float(milling(xy, h)) if n > 1 else None,
        "O": float(np.mean(cov)) if cov else None,
        "collisions": float(collision_agents(xy / radius_m, radius=contact)) / n if n else None,
    }


class FrameRate:
    """The frame rate and skipped frames as the administrator's loop sees them, for the page
    (``summary.json`` ``health`` has the final figures, from the log).

    ``designed_fps``: ``1 / frame_period_s``; ``per``: what the achieved rate counts frames
    per, ``"wall second"`` (realtime) or ``"scene second"`` (lockstep, as ``summary.json``);
    ``recent_s``: the wall window of ``recent_wall_fps``."""

    def __init__(self, designed_fps: float, per: str = "wall second", recent_s: float = 5.0) -> None:
        self.designed_fps, self.per, self.recent_s = float(designed_fps), per, float(recent_s)
        self.frames = 0
        self.skipped = 0
        self.robot_frames = 0
        self.seen_robot_frames = 0
        self._first: tuple[float, float] | None = None  # (wall s, run s) of the first frame
        self._last: tuple[float, float] = (0.0, 0.0)
        self._last_world: int | None = None
        self._recent: deque = deque()

    def frame(
        self, wall_s: float, run_s: float, world_frame: int | None = None, seen: int = 0, robots: int = 0
    ) -> None:
        """One frame processed at ``wall_s`` (s, monotonic), ``run_s`` (s, the run's clock);
        ``world_frame``: the source's frame number (a gap counts as skipped frames), ``seen``
        of ``robots`` robots tracked in it."""
        self.frames += 1
        if world_frame is not None:
            if self._last_world is not None and world_frame > self._last_world + 1:
                self.skipped += world_frame - self._last_world - 1
            self._last_world = int(world_frame)
        self.robot_frames += robots
        self.seen_robot_frames += seen
        if self._first is None:
            self._first = (wall_s, run_s)
        self._last = (wall_s, run_s)
        self._recent.append(wall_s)
        while self._recent and wall_s - self._recent[0] > self.recent_s:
            self._recent.popleft()

    def figures(self) -> dict:
        """``achieved_fps`` (frames per ``achieved_per``, over the run so far), ``wall_fps``,
        ``recent_wall_fps`` (the last ``recent_s``), ``designed_fps``, ``frames``,
        ``skipped_frames``, ``skipped_fraction`` (of the source's frames), ``tracked_fraction``
        (of the robot-frames); a rate is ``None`` before two frames."""
        wall_fps = achieved = recent = None
        if self._first is not None and self.frames >= 2:
            wall_span, run_span = self._last[0] - self._first[0], self._last[1] - self._first[1]
            wall_fps = (self.frames - 1) / wall_span if wall_span > 0 else None
            scene_fps = (self.frames - 1) / run_span if run_span > 0 else None
            achieved = scene_fps if self.per == "scene second" else wall_fps
            if len(self._recent) >= 2 and self._recent[-1] > self._recent[0]:
                recent = (len(self._recent) - 1) / (self._recent[-1] - self._recent[0])
        total = self.frames + self.skipped
        return {
            "achieved_fps": _finite(achieved, 2),
            "achieved_per": self.per,
            "wall_fps": _finite(wall_fps, 2),
            "recent_wall_fps": _finite(recent, 2),
            "designed_fps": _finite(self.designed_fps, 3),
            "frames": self.frames,
            "skipped_frames": self.skipped,
            "skipped_fraction": round(self.skipped / total, 4) if total else 0.0,
            "tracked_fraction": _finite(self.seen_robot_frames / self.robot_frames) if self.robot_frames else None,
        }


def run_health(
    rate: dict,
    lost_robots: list[int],
    min_rate_fraction: float,
    max_skipped_fraction: float,
    max_robots_lost: int,
    final: bool = False,
    min_tracked_fraction: float = 0.0,
) -> dict:
    """The run's health as the administrator knows it (``rate``: :meth:`FrameRate.figures`,
    whose tracked fraction is judged against ``min_tracked_fraction``; ``lost_robots``: robots
    not followed now), against the thresholds of ``[health]``: ``{"degraded": [reasons],
    "lost_robots", "final"}``; ``final``: the run is over (the last word is still
    ``summary.json`` ``health``, from the whole log)."""
    designed, achieved = rate["designed_fps"], rate["achieved_fps"]
    reasons = [
        None
        if achieved is None or not designed
        else rate_reason(achieved, rate["achieved_per"], designed, min_rate_fraction, "health.min_rate_fraction"),
        skipped_reason(rate["skipped_frames"], rate["skipped_fraction"], "the source's", max_skipped_fraction),
        tracked_reason(rate.get("tracked_fraction"), min_tracked_fraction),
        lost_reason(lost_robots, "lost", max_robots_lost),
    ]
    degraded = [r for r in reasons if r is not None]
    return {"degraded": degraded, "lost_robots": sorted(lost_robots), "final": bool(final)}


BATTERY_NAMES = {1: "ok", 2: "low", 3: "critical"}  # the worker's battery_state counter


def health_table(control, robots, latency_ms: dict[int, float]) -> dict:
    """Every robot's worker and every host as the page's tables show them, from the control
    plane (``administrator.hub.ControlServer``). ``latency_ms``: robot -> its newest
    capture -> command time, shown for workers on this host only (the worker's clock is this
    one only there)."""
    now = time.monotonic_ns()
    here = socket.gethostname()
    rows = []
    for rb in robots:
        w = control.workers.get(rb)
        if w is None:
            rows.append(
                {
                    "robot": rb,
                    "state": "absent",
                    "host": "",
                    "pid": "",
                    "heard_ms": None,
                    "latency_ms": None,
                    "link": "",
                    "reason": "",
                    "yaw_deg": None,
                    "stale_dropped": 0,
                    "invalid_dropped": 0,
                    "battery_v": None,
                    "battery": "",
                }
            )
            continue
        c = w.telemetry.counters if w.telemetry is not None else {}
        rows.append(
            {
                "robot": rb,
                "state": w.state,
                "host": w.host,
                "pid": w.pid,
                "heard_ms": (now - w.last_heard_ns) / 1e6 if w.last_heard_ns else None,
                "latency_ms": latency_ms.get(rb) if w.host == here else None,
                "link": w.telemetry.link if w.telemetry is not None else "",
                "reason": w.reason,
                "yaw_deg": None if "yaw_offset_mdeg" not in c else round(c["yaw_offset_mdeg"] / 1000.0, 1),
                "stale_dropped": int(c.get("stale_dropped", 0)),
                "invalid_dropped": int(c.get("invalid_dropped", 0)),
                # the worker's telemetry: battery_mv, battery_state 0 unread, 1 ok, 2 low, 3 critical
                "battery_v": c["battery_mv"] / 1000.0 if c.get("battery_mv") else None,
                "battery": BATTERY_NAMES.get(c.get("battery_state", 0), ""),
            }
        )
    load = os.getloadavg()
    hosts = [
        {
            "name": here,
            "state": "up",
            "detail": f"administrator pid {os.getpid()}; load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}",
        }
    ]
    for h in control.hosts.values():
        st = h.status
        detail = "" if st is None else ", ".join(f"robot {k}: {v}" for k, v in sorted(st.states.items()))
        if st is not None and any(st.restarts.values()):
            detail += "; restarts " + ", ".join(f"{k}: {v}" for k, v in sorted(st.restarts.items()) if v)
        hosts.append({"name": h.name, "state": h.state, "detail": detail})
    return {"robots": rows, "hosts": hosts}
