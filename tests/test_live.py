"""The live view: its server on loopback (who may use it, what it accepts), and the page in
headless Chromium against a real ``flock run`` (the page loads, the view updates, a click
moves the anchor, stop-all stops every emulated robot).

The browser test needs Debian's Chromium (``/usr/bin/chromium``; ``.ci/run`` installs it)
and playwright (a test dependency, driving that Chromium: its own browser download is never
used). Without them it is skipped, unless ``VISFLOCK_REQUIRE_BROWSER=1`` (CI) makes that a
failure.
"""

from __future__ import annotations

import http.client
import json
import os
import shutil
import time

import numpy as np
import pytest

from administrator.live import ACTION_HEADER, LiveServer, LiveSettings, LiveState, fleet_token, snapshot
from shared.errors import ConfigError

pytestmark = pytest.mark.rig

INFO = {
    "robots": 2,
    "clock": "lockstep",
    "arena_m": [[-1.0, -1.0], [1.0, 1.0]],
    "robot_radius_m": 0.035,
    "anchor_radius_m": 0.28,
    "anchor": True,
    "camera_view": False,
    "history_points": 100,
}


def one_snapshot(frame: int, scene_s: float) -> dict:
    import numpy as np

    robots = [
        {"id": 0, "x_m": 0.1, "y_m": 0.2, "heading_rad": 0.3},
        {"id": 1, "x_m": float("nan"), "y_m": float("nan"), "heading_rad": float("nan")},
    ]
    panos = {0: {"edges": np.array([[-0.5, -0.4]]), "anchor": np.array([1.0, 1.2])}}
    return snapshot(
        frame,
        scene_s,
        0.0,
        robots,
        (0.0, 0.0),
        None,
        panos,
        {"P": 0.5, "M": float("nan"), "O": 0.1, "collisions": 0.0},
        {"robots": [], "hosts": []},
    )


class Served:
    def __init__(self, settings: LiveSettings | None = None, info: dict | None = None) -> None:
        self.stops: list[str] = []
        self.state = LiveState(info or INFO, 100)
        self.server = LiveServer(settings or LiveSettings(), self.state, self.stops.append)

    def __enter__(self) -> Served:
        self.server.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.server.close()

    def request(
        self,
        method: str,
        path: str,
        body: dict | bytes | None = None,
        headers: dict | None = None,
        host: str | None = None,
    ) -> tuple[int, bytes, http.client.HTTPResponse]:
        conn = http.client.HTTPConnection("127.0.0.1", self.server.port, timeout=5)
        try:
            data = json.dumps(body).encode() if isinstance(body, dict) else body
            h = {"Host": host or f"127.0.0.1:{self.server.port}", **(headers or {})}
            conn.request(method, path, body=data, headers=h)
            resp = conn.getresponse()
            return resp.status, resp.read(), resp
        finally:
            conn.close()


def test_the_page_and_the_state_are_served_and_updated():
    with Served() as s:
        code, body, _ = s.request("GET", "/")
        assert code == 200 and b"STOP ALL ROBOTS" in body
        code, body, _ = s.request("GET", "/state.json")
        assert code == 200 and json.loads(body)["frame"] == -1
        s.state.update(one_snapshot(5, 0.125))
        s.state.update(one_snapshot(6, 0.150))
        got = json.loads(s.request("GET", "/state.json")[1])
        assert got["frame"] == 6 and got["info"]["robots"] == 2
        assert got["robots"][1]["x_m"] is None  # NaN is not JSON: an unseen robot has no position
        assert [h[0] for h in got["history"]] == [0.125, 0.15] and got["history"][0][2] is None
        assert got["panoramas"]["0"]["edges"] == [[-0.5, -0.4]]
        newer = json.loads(s.request("GET", "/state.json?since=0.125")[1])
        assert [h[0] for h in newer["history"]] == [0.15]
        assert s.request("GET", "/state.json?since=x")[0] == 400
        assert s.request("GET", "/view.jpg")[0] == 404  # no camera picture yet
        s.state.set_view(b"\xff\xd8jpeg")
        code, body, resp = s.request("GET", "/view.jpg")
        assert code == 200 and body == b"\xff\xd8jpeg" and resp.getheader("Content-Type") == "image/jpeg"


def test_a_foreign_host_header_is_refused_on_loopback():
    """DNS rebinding: a page of some other site whose name resolves to 127.0.0.1."""
    with Served() as s:
        assert s.request("GET", "/", host="evil.example:80")[0] == 403
        assert s.request("POST", "/stop", {}, {ACTION_HEADER: "1"}, host="evil.example")[0] == 403
        assert s.stops == []
        assert s.request("GET", "/", host=f"localhost:{s.server.port}")[0] == 200


def test_stop_all_needs_the_action_header_then_stops():
    with Served() as s:
        code, _, _ = s.request("POST", "/stop", {})  # what a cross-site form could send
        assert code == 403 and s.stops == [] and not s.state.stop_requested.is_set()
        code, body, _ = s.request("POST", "/stop", {}, {ACTION_HEADER: "1", "Content-Type": "application/json"})
        assert code == 200 and json.loads(body) == {"stopping": True}
        assert len(s.stops) == 1 and s.stops[0].startswith("stop-all") and s.state.stop_requested.is_set()
        assert json.loads(s.request("GET", "/state.json")[1])["stop_requested"] is True


def test_the_anchor_is_moved_within_the_arena_only():
    act = {ACTION_HEADER: "1"}
    with Served() as s:
        assert s.request("POST", "/anchor", {"x_m": 0.5, "y_m": -0.25}, act)[0] == 200
        assert s.state.anchor_request == (0.5, -0.25)
        for bad in ({"x_m": 5.0, "y_m": 0.0}, {"x_m": "a", "y_m": 0.0}, {"x_m": True, "y_m": 0.0}, {"y_m": 0.0}):
            code, body, _ = s.request("POST", "/anchor", bad, act)
            assert code == 400, bad
        assert s.request("POST", "/anchor", b"not json", act)[0] == 400
        assert s.request("POST", "/anchor", b"[1, 2]", act)[0] == 400
        assert s.request("POST", "/anchor", b"x" * 5000, act)[0] == 413
        assert s.state.anchor_request == (0.5, -0.25)
        assert s.request("POST", "/anchor", {"reset": True}, act)[0] == 200
        assert s.state.anchor_request is None
    with Served(info={**INFO, "anchor": False}) as s:
        assert s.request("POST", "/anchor", {"x_m": 0.0, "y_m": 0.0}, act)[0] == 409


def test_a_wider_bind_needs_the_fleets_token(tmp_path):
    with pytest.raises(ConfigError, match="live.host.*live.token_file"):
        LiveSettings(host="0.0.0.0")
    with pytest.raises(ConfigError, match="live.port"):
        LiveSettings(port=70000)
    short = tmp_path / "short"
    short.write_text("abc")
    with pytest.raises(ConfigError, match="shorter than 16"):
        LiveSettings(host="0.0.0.0", token_file=str(short)).token()
    with pytest.raises(ConfigError, match="cannot read"):
        LiveSettings(host="0.0.0.0", token_file=str(tmp_path / "missing")).token()
    token = fleet_token(b"k" * 32)
    assert len(token) == 64 and token == fleet_token(b"k" * 32) != fleet_token(b"j" * 32)
    path = tmp_path / "live.token"
    path.write_text(token + "\n")
    # bound on loopback here (the test touches nothing else), with the token a wide bind needs
    with Served(LiveSettings(host="127.0.0.1", token_file=str(path))) as s:
        assert s.request("GET", "/")[0] == 401
        assert s.request("GET", "/state.json", headers={"Authorization": "Bearer wrong"})[0] == 401
        assert s.request("GET", "/state.json", headers={"Authorization": f"Bearer {token}"})[0] == 200
        code, _, resp = s.request("GET", f"/?token={token}")
        assert code == 200
        cookie = resp.getheader("Set-Cookie")
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie
        jar = cookie.split(";")[0]
        assert s.request("GET", "/state.json", headers={"Cookie": jar})[0] == 200
        assert s.request("POST", "/stop", {}, {"Cookie": "visflock_live=nope", ACTION_HEADER: "1"})[0] == 401
        assert s.stops == []


def test_the_server_closes_promptly_with_a_client_connected():
    """A browser tab left open (a keep-alive connection) does not hold the administrator."""
    with Served() as s:
        conn = http.client.HTTPConnection("127.0.0.1", s.server.port, timeout=5)
        conn.request("GET", "/state.json", headers={"Host": f"127.0.0.1:{s.server.port}"})
        conn.getresponse().read()
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 3.0
    conn.close()


# -- the page in a browser against a real run -------------------------------------------------

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-sync",
    "--disable-background-networking",
    "--disable-component-update",
]


def _browser_or_skip():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    if sync_playwright is None or CHROMIUM is None:
        why = "the live view's browser test needs playwright and Debian's chromium (apt-get install chromium)"
        if os.environ.get("VISFLOCK_REQUIRE_BROWSER") == "1":
            pytest.fail(why)
        pytest.skip(why)
    return sync_playwright


def test_the_live_page_in_chromium_shows_the_run_moves_the_anchor_and_stops_every_robot(tmp_path):
    from deploy.run.log import read_log

    from runhelp import FlockRun, write_config

    sync_playwright = _browser_or_skip()
    out = tmp_path / "run"
    cfg = write_config(
        tmp_path / "run.toml", robots=3, duration_s=600.0, clock="lockstep", record_every=0, video_every=4, seed=3
    )
    run = FlockRun(out, cfg, tmp_path)
    try:
        # the browser starts while the run does (each takes seconds), and opens the page once it is served
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            try:
                # the page's CSP forbids eval; playwright's wait_for_function needs it
                page = browser.new_context(bypass_csp=True).new_page()
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                run.wait_line(
                    lambda line: line.startswith("live view: http://127.0.0.1:"), 600, "the live view's address"
                )
                url = json.loads((out / "live.json").read_text())["url"]
                run.wait_frame(20, 120)
                page.goto(url)
                page.wait_for_function(
                    "document.getElementById('run-info').textContent === '3 robots, lockstep'", timeout=20_000
                )
                first = int(page.text_content("#frame"))
                page.wait_for_function(
                    f"parseInt(document.getElementById('frame').textContent) > {first + 10}", timeout=30_000
                )
                assert page.text_content("#phase").startswith("running")
                page.wait_for_function("document.querySelectorAll('#panoramas canvas').length === 3", timeout=10_000)
                page.wait_for_function(
                    "document.querySelectorAll('#health tbody tr td.ok').length === 3", timeout=10_000
                )
                page.wait_for_function("document.getElementById('camera').naturalWidth > 0", timeout=20_000)
                # a click at the canvas's centre puts the anchor at the arena's centre
                box = page.locator("#overhead").bounding_box()
                page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
                page.wait_for_function(
                    "document.getElementById('anchor-info').textContent.startsWith('anchor asked')", timeout=10_000
                )
                state = page.evaluate("fetch('/state.json').then(r => r.json())")
                (x0, y0), (x1, y1) = state["info"]["arena_m"]
                asked = state["anchor_request"]
                assert asked == pytest.approx([(x0 + x1) / 2, (y0 + y1) / 2], abs=0.02 * (x1 - x0))

                def anchor_followed():
                    s = page.evaluate("fetch('/state.json').then(r => r.json())")
                    return s["anchor_m"] == pytest.approx(asked, abs=1e-3)

                deadline = time.monotonic() + 20
                while not anchor_followed():
                    assert time.monotonic() < deadline, "the loop did not take the anchor the page asked for"
                    page.wait_for_timeout(100)
                page.click("#stop-all")
                page.wait_for_function(
                    "document.getElementById('phase').textContent.startsWith('stopping')"
                    " || document.getElementById('phase').textContent.startsWith('ended')"
                    " || document.getElementById('phase').textContent.includes('stop asked')",
                    timeout=10_000,
                )
                assert errors == []
            finally:
                browser.close()
        code = run.wait(120)
    finally:
        run.kill()
    assert code == 130, run.lines[-10:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop_reason"].startswith("stop-all (live view")
    assert summary["all_stopped"] is True
    assert all(r["speed"] == 0 for r in summary["world_after_workers"])
    records = list(read_log(out / "log.bin"))
    stop = [r for r in records if r.get("k") == "stop"]
    assert stop and sorted(stop[0]["acked"]) == [0, 1, 2]  # every worker acknowledged STOP
    frames = [r for r in records if r.get("k") == "frame"]
    moved = [f for f in frames if f["anchor_m"] is not None]
    assert moved and moved[-1]["anchor_m"] == pytest.approx(asked, abs=1e-9)
    assert summary["frames"] < 600 / 0.025 / 2  # it did stop early


def test_the_fleet_administrators_live_view_shows_the_world_and_stops_it(tmp_path):
    """``flock loop admin FLEET`` serves the same page: the world's robots, the published
    panoramas, the fleet's (here absent) workers; stop-all ends the administrator, which
    sends every robot STOP on its way out."""
    import subprocess
    import sys
    from pathlib import Path

    import tomli_w

    from deploy.processes import flock_argv, free_port, spawn, stop
    from sim.world.client import WorldClient

    world = spawn(flock_argv("world", "--robots", "3", "--clock", "realtime"), ready=True, timeout_s=30)
    admin = None
    try:
        info = world.info
        fleet = tmp_path / "fleet.toml"
        fleet.write_text(
            tomli_w.dumps(
                {
                    "name": "livetest",
                    "security": {"mode": "plain"},
                    "administrator": {
                        "host": "cam",
                        "address": "127.0.0.1",
                        "control_port": free_port(),
                        "data_port": free_port(),
                    },
                    "hosts": [{"name": "cam", "address": "127.0.0.1", "adapters": [{"name": "hci0"}]}],
                    "robots": [{"name": n} for n in info["names"]],
                }
            ),
            encoding="utf-8",
        )
        admin = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "deploy.cli",
                "loop",
                "admin",
                str(fleet),
                "--world-control",
                info["control"],
                "--world-poses",
                info["poses"],
                "--duration",
                "120",
            ],
            cwd=Path(__file__).resolve().parents[1],
            stdout=subprocess.PIPE,
            text=True,
        )
        events = {}
        deadline = time.monotonic() + 60
        while "ready" not in events:
            assert time.monotonic() < deadline, events
            line = admin.stdout.readline()
            assert line, "the administrator exited before it was ready"
            ev = json.loads(line)
            events[ev["event"]] = ev
        url = events["ready"]["live"]
        assert url and url == events["live"]["url"] and url.startswith("http://127.0.0.1:")
        port = int(url.rsplit(":", 1)[1].strip("/"))

        def get(path: str) -> dict:
            conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
            try:
                conn.request("GET", path, headers={"Host": f"127.0.0.1:{port}"})
                return json.loads(conn.getresponse().read())
            finally:
                conn.close()

        deadline = time.monotonic() + 30
        while get("/state.json")["frame"] < 5:
            assert time.monotonic() < deadline, "the fleet administrator's page never updated"
            time.sleep(0.05)  # polling the page's own state: nothing to connect
        state = get("/state.json")
        with WorldClient(info["control"], timeout_s=5) as wc:
            truth = wc.snapshot().positions
        assert len(state["robots"]) == 3 and state["info"]["clock"] == "realtime"
        got = np.array([[r["x_m"], r["y_m"]] for r in state["robots"]])
        assert np.abs(got - truth).max() < 0.05  # the world's true poses (robots stand still)
        assert len(state["panoramas"]) == 3 and all(r["state"] == "absent" for r in state["health"]["robots"])
        assert state["health"]["hosts"][0]["state"] == "up" and state["phase"] == "running"
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        conn.request("POST", "/stop", body=b"{}", headers={"Host": f"127.0.0.1:{port}", ACTION_HEADER: "1"})
        assert conn.getresponse().status == 200
        conn.close()
        assert admin.wait(20) == 0  # stop-all ended it long before its 120 s
        rest = [json.loads(line) for line in admin.stdout.read().splitlines() if line.startswith("{")]
        assert any(e["event"] == "stopped" for e in rest)
    finally:
        if admin is not None and admin.poll() is None:
            admin.kill()
            admin.wait(5)
        stop(world, 5)


def test_clients_that_hang_up_are_counted_not_printed(capfd):
    import socket
    import struct

    with Served() as s:
        for _ in range(20):
            c = socket.create_connection(("127.0.0.1", s.server.port), timeout=5)
            c.sendall(b"GET /state.json HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # the headers never end
            c.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            c.close()  # a reset, as a flood or a killed browser leaves
        deadline = time.monotonic() + 10
        while s.server._httpd.clients_gone == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s.server._httpd.clients_gone > 0
        assert s.request("GET", "/state.json")[0] == 200  # still serving
    assert "Traceback" not in capfd.readouterr().err
