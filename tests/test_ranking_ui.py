"""The human ranking page: submissions -> rankings, video encoding, the HTTP API, and a real
headless Chromium driving the page (standalone ``lerobot-prefpi-rank`` and inside the driver).

Browser tests need Debian's ``chromium`` + ``chromium-driver`` and Selenium
(``bash scripts/install_browser.sh``). Without them they fail under CI=true and skip locally.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

import lerobot_prefpi  # noqa: F401
from lerobot_prefpi.io import atomic_write_json, atomic_write_npz
from lerobot_prefpi.ranking import Ranking, RolloutSummary, select_top_successful
from lerobot_prefpi.ranking_ui import core
from lerobot_prefpi.ranking_ui.episodes import read_rollouts
from lerobot_prefpi.ranking_ui.server import RankingServer, RankingSession
from lerobot_prefpi.ranking_ui.video import encode_mp4, video_path, views_in
from lerobot_prefpi.steering.preferences import FileSource, HeightPreference, PreferenceConfig

CHROMIUM = os.environ.get("PREFPI_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("PREFPI_CHROMEDRIVER", "/usr/bin/chromedriver")
BROWSER_COMMAND_TIMEOUT_S = 120


# ---- a synthetic iteration on disk ----------------------------------------------------------


def fake_iteration(d: Path, success=(True, True, False, True, None), cams=("agentview", "wrist"), render=True,
                   length=12, size=48) -> Path:
    """``d/rollouts`` as the driver writes it: N episodes with two cameras and render frames."""
    rollouts = d / "rollouts"
    rng = np.random.default_rng(0)
    for ep, ok in enumerate(success):
        frames = {"observation.state": rng.normal(size=(length, 7)).astype(np.float32),
                  "action": rng.normal(size=(length, 7)).astype(np.float32)}
        for c, cam in enumerate(cams):
            img = np.zeros((length, size, size, 3), np.uint8)
            img[..., c] = 60
            for t in range(length):  # a square moving across the frame
                x = (t * 3 + ep * 5) % (size - 8)
                img[t, 10:18, x:x + 8] = (255, 200, 40)
            frames[f"observation.images.{cam}"] = img
        atomic_write_npz(rollouts / f"ep_{ep:04d}.npz", frames)
        if render:
            atomic_write_npz(rollouts / f"ep_{ep:04d}.render.npz",
                             {"frames": rng.integers(0, 255, (length, 30, 40, 3), dtype=np.uint8)})
        atomic_write_json(rollouts / f"ep_{ep:04d}.json", {
            "episode": ep, "seed": ep, "success": ok, "length": length, "failure_reason": "",
            "metrics": {"max_height_grasped": 0.01 * ep, "completion_time": 2.0 - 0.1 * ep}, "trajectory": {}})
    return d


# ---- submissions -> rankings ----------------------------------------------------------------


def test_pick_becomes_full_order_that_selects_exactly_the_picks():
    """For random success flags, person's marks and fractions: the pick is what the driver selects."""
    rng = random.Random(0)
    for _ in range(500):
        n = rng.randint(1, 50)
        success = {e: rng.random() < 0.5 for e in range(n)}
        marks = {e: rng.random() < 0.5 for e in rng.sample(range(n), rng.randint(0, n))}
        fraction = rng.choice([0.1, 0.25, 0.4, 0.5, 1 / 3, 0.9, 1.0])
        ok = [e for e in range(n) if marks.get(e, success[e])]
        need = core.needed_count(success, marks, fraction)
        picked = rng.sample(ok, need)
        ranking = core.ranking_from_pick(picked, success, marks, fraction, source="web")
        assert sorted(ranking.order) == list(range(n))
        assert ranking.order[:need] == picked
        # what the driver does: its success dict, the ranking's overrides on top
        assert select_top_successful(ranking, success, fraction) == picked
        # only marks that change a verdict are kept, and they carry the person's call
        assert all(marks[e] == v and success[e] != v for e, v in ranking.success_overrides.items())


@pytest.mark.parametrize("picked, marks, match", [
    ([0], {}, r"pick exactly 2 .* you picked 1"),
    ([0, 1, 3], {}, r"pick exactly 2"),
    ([0, 2], {}, r"episodes \[2\] are marked failed"),
    ([0, 1], {1: False}, r"episodes \[1\] are marked failed"),
    ([0, 9], {}, r"unknown episodes \[9\]"),
    ([0, 0], {}, r"repeat \[0\]"),
    (["x"], {}, r"episode numbers"),
])
def test_pick_refusals(picked, marks, match):
    success = {0: True, 1: True, 2: False, 3: True}  # 3 successful -> ceil(1.2) = 2
    with pytest.raises(core.SubmissionError, match=match):
        core.ranking_from_pick(picked, success, marks, 0.4, source="web")


def test_marks_change_the_count_and_order_submissions():
    success = {0: False, 1: False, 2: False, 3: False}
    assert core.needed_count(success, {}, 0.4) == 0
    r = core.ranking_from_pick([], success, {}, 0.4, source="web")  # nothing succeeded: empty pick is valid
    assert r.order == [0, 1, 2, 3] and select_top_successful(r, success, 0.4) == []
    marks = {0: True, 2: True, 3: True}  # hardware: success judged by eye
    assert core.needed_count(success, marks, 0.4) == 2
    r = core.ranking_from_submission({"mode": "pick", "picked": [3, 0], "success_overrides": {"0": True, "2": True,
                                      "3": True}}, success, 0.4, source="web")
    assert r.order == [3, 0, 2, 1] and r.success_overrides == {0: True, 2: True, 3: True}
    assert select_top_successful(r, success, 0.4) == [3, 0]
    r = core.ranking_from_submission({"mode": "order", "order": [2, 1, 0, 3]}, success, 0.4, source="web")
    assert r.order == [2, 1, 0, 3] and r.success_overrides == {}
    with pytest.raises(core.SubmissionError, match=r"missing ids \[3\]"):
        core.ranking_from_submission({"mode": "order", "order": [2, 1, 0]}, success, 0.4, source="web")
    with pytest.raises(core.SubmissionError, match="unknown episodes"):
        core.ranking_from_submission({"mode": "order", "order": [0, 1, 2, 3], "success_overrides": {"7": True}},
                                     success, 0.4, source="web")
    with pytest.raises(core.SubmissionError, match="mode must be one of"):
        core.ranking_from_submission({"mode": "best"}, success, 0.4, source="web")


def test_pending_file_round_trip_and_file_source_reads_it(tmp_path):
    ranking = Ranking(order=[2, 0, 1], success_overrides={1: True}, source="web")
    path = core.write_pending(tmp_path, 3, ranking)
    assert core.read_pending(tmp_path, 3, [0, 1, 2]).to_json() == ranking.to_json()
    with pytest.raises(ValueError, match="iteration 3, not 4"):
        core.read_pending(tmp_path, 4, [0, 1, 2])
    with pytest.raises(ValueError, match=r"missing ids \[3\]"):
        core.read_pending(tmp_path, 3, [0, 1, 2, 3])
    assert core.read_pending(tmp_path / "none", 0, [0]) is None
    # the driver's file source can consume it: '{iteration_dir}/ranking.pending.json'
    summaries = [RolloutSummary(e, True, {}, 1) for e in range(3)]
    got = FileSource("{iteration_dir}/ranking.pending.json").rank(3, summaries, tmp_path)
    assert got.order == [2, 0, 1] and got.success_overrides == {1: True}
    assert path.name == "ranking.pending.json"


def test_read_rollouts_reads_the_drivers_verdicts(tmp_path):
    from lerobot_prefpi.steering import rollout

    fake_iteration(tmp_path, success=(True, None))
    infos = read_rollouts(tmp_path)
    assert [(i.episode, i.detected, i.success) for i in infos] == [(0, True, True), (1, None, False)]
    assert [rollout.load_episode(tmp_path / "rollouts", 0).success] == [True]


# ---- video ----------------------------------------------------------------------------------


def test_encode_mp4_h264_yuv420p_even_upscaled(tmp_path):
    import av

    frames = np.random.default_rng(0).integers(0, 255, (9, 37, 51, 3), dtype=np.uint8)  # odd, tiny
    path = encode_mp4(frames, tmp_path / "v.mp4", fps=10)
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264" and s.codec_context.pix_fmt == "yuv420p"
        decoded = list(c.decode(s))
    assert len(decoded) == 9
    assert decoded[0].width % 2 == 0 and decoded[0].height % 2 == 0 and min(decoded[0].width, decoded[0].height) >= 160
    head = path.read_bytes()[:4096]
    assert head.index(b"moov") < head.index(b"mdat") if b"mdat" in head else b"moov" in head  # faststart
    with pytest.raises(ValueError, match=r"\(T, H, W, 3\)"):
        encode_mp4(np.zeros((3, 8, 8), np.uint8), tmp_path / "bad.mp4")


def test_views_and_reencode_only_when_stale(tmp_path):
    from lerobot_prefpi.ranking_ui.video import encode_episode_videos

    fake_iteration(tmp_path, success=(True,))
    assert sorted(views_in(tmp_path / "rollouts", 0)) == ["agentview", "render", "wrist"]
    v = encode_episode_videos(tmp_path, 0)
    assert v == {k: video_path(tmp_path, 0, k) for k in ("agentview", "wrist", "render")}
    mtimes = {k: p.stat().st_mtime_ns for k, p in v.items()}
    encode_episode_videos(tmp_path, 0)
    assert {k: p.stat().st_mtime_ns for k, p in v.items()} == mtimes


# ---- the HTTP API (no browser) -------------------------------------------------------------


def _http(method, url, body=None, headers=None):
    data = None if body is None else json.dumps(body).encode()
    h = {"Content-Type": "application/json"} if body is not None else {}
    req = urllib.request.Request(url, data=data, method=method, headers={**h, **(headers or {})})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


def _session(d: Path, fraction=0.4, iteration=0) -> RankingSession:
    infos = read_rollouts(d)
    return RankingSession(iteration=iteration, iteration_dir=d, rollouts=infos,
                          success={r.episode: r.success for r in infos}, top_fraction=fraction)


def _wait_status(server, status, timeout=30):
    t0 = time.monotonic()
    while server.session.status != status:
        assert time.monotonic() - t0 < timeout, f"status stayed {server.session.status}"
        time.sleep(0.05)


def test_http_api_validates_saves_and_serves_ranges(tmp_path):
    d = fake_iteration(tmp_path / "iter_000")  # success: T T F T None -> 3 successful -> pick 2
    server = RankingServer("127.0.0.1", 0)
    try:
        url = server.url
        assert re.fullmatch(r"http://127\.0\.0\.1:\d+/", url) and server.loopback_only
        code, body, _ = _http("GET", url + "api/state")
        assert code == 200 and json.loads(body)["status"] == "idle"
        session = server.show(_session(d))
        _wait_status(server, "ranking")
        st = json.loads(_http("GET", url + "api/state")[1])
        assert st["iteration"] == 0 and st["top_fraction"] == 0.4 and len(st["rollouts"]) == 5
        assert [r["detected"] for r in st["rollouts"]] == [True, True, False, True, None]
        assert sorted(st["rollouts"][0]["videos"]) == ["agentview", "render", "wrist"]
        vurl = url + st["rollouts"][0]["videos"]["wrist"].lstrip("/")
        code, whole, h = _http("GET", vurl)
        assert code == 200 and h["Content-Type"] == "video/mp4" and h["Accept-Ranges"] == "bytes"
        code, part, h = _http("GET", vurl, headers={"Range": "bytes=10-99"})
        assert code == 206 and part == whole[10:100] and h["Content-Range"] == f"bytes 10-99/{len(whole)}"
        assert _http("GET", vurl, headers={"Range": "bytes=-16"})[1] == whole[-16:]
        assert _http("GET", url + "video/0000/0/wrist.mp4")[0] == 404  # other token
        assert _http("GET", url + "static/../server.py")[0] == 404
        ident = {"iteration": 0, "token": st["token"]}
        # draft: saved server side, returned on reload
        assert _http("PUT", url + "api/draft", {**ident, "draft": {"picked": [3]}})[0] == 200
        assert json.loads(_http("GET", url + "api/state")[1])["draft"] == {"picked": [3]}
        # refusals, each with a message for the page
        for body, msg in [({**ident, "mode": "pick", "picked": [0]}, "pick exactly 2"),
                          ({**ident, "mode": "pick", "picked": [0, 2]}, "marked failed"),
                          ({**ident, "mode": "pick", "picked": [0, 17]}, "unknown episodes [17]"),
                          ({**ident, "mode": "order", "order": [0, 1, 2, 3]}, "missing ids [4]"),
                          ({"iteration": 1, "token": st["token"], "mode": "pick", "picked": [0, 1]}, "reload the page"),
                          ({"iteration": 0, "token": "feed", "mode": "pick", "picked": [0, 1]}, "reload the page")]:
            code, resp, _ = _http("POST", url + "api/submit", body)
            assert code == 422 and msg in json.loads(resp)["error"], (body, resp)
        assert not core.pending_path(d).exists()
        # cross-site form posts and DNS rebinding
        req = urllib.request.Request(url + "api/submit", data=b"mode=pick", method="POST",
                                     headers={"Content-Type": "application/x-www-form-urlencoded"})
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req, timeout=5)
        assert e.value.code == 422
        assert _http("GET", url + "api/state", headers={"Host": "evil.example:80"})[0] == 403
        # a valid pick, with the person marking episode 4 (no detector) succeeded: 4 ok -> ceil(1.6) = 2
        ok = {**ident, "mode": "pick", "picked": [4, 1], "success_overrides": {"4": True}}
        code, resp, _ = _http("POST", url + "api/submit", ok)
        assert code == 200 and json.loads(resp)["preferred"] == [4, 1]
        ranking = server.wait(session, timeout_s=5)
        assert ranking.order == [4, 1, 0, 3, 2] and ranking.success_overrides == {4: True}
        assert json.loads(core.pending_path(d).read_text())["order"] == [4, 1, 0, 3, 2]
        code, resp, _ = _http("POST", url + "api/submit", ok)
        assert code == 422 and "already submitted" in json.loads(resp)["error"]
        assert json.loads(_http("GET", url + "api/state")[1])["submitted"]["preferred"] == [4, 1]
    finally:
        server.close()


def test_wait_times_out_with_an_actionable_message(tmp_path):
    d = fake_iteration(tmp_path, success=(True,), cams=(), render=False)
    server = RankingServer("127.0.0.1", 0)
    try:
        session = server.show(_session(d))
        with pytest.raises(TimeoutError, match="resume=true"):
            server.wait(session, timeout_s=0.3)
    finally:
        server.close()


@dataclass
class Wrapper:  # the preference part of SteerConfig
    preference: PreferenceConfig = field(default_factory=HeightPreference)


def test_web_source_returns_an_earlier_submission_without_asking(tmp_path):
    from lerobot_prefpi.ranking_ui.web import WebSource

    d = fake_iteration(tmp_path / "iter_000", success=(True, False), cams=(), render=False)
    core.write_pending(d, 0, Ranking(order=[1, 0], source="web"))
    src = WebSource(port=0, timeout_s=0.5, top_fraction=0.4)
    try:
        got = src.rank(0, [RolloutSummary(0, True, {}, 12), RolloutSummary(1, False, {}, 12)], d)
        assert got.order == [1, 0] and src.server.session is None  # nothing was put on the page
    finally:
        src.close()


def test_off_loopback_every_request_needs_the_access_secret(tmp_path, caplog):
    d = fake_iteration(tmp_path / "iter_000")
    server = RankingServer("0.0.0.0", 0)
    try:
        secret = server.secret
        assert secret and server.url.endswith(f"/?access={secret}")
        base = f"http://127.0.0.1:{server.port}/"
        server.show(_session(d))
        _wait_status(server, "ranking")
        with caplog.at_level("WARNING"):
            assert _http("GET", base)[0] == 403
            assert _http("GET", base + "api/state")[0] == 403
            assert _http("GET", base + "?access=wrong")[0] == 403
        assert "refused GET / from 127.0.0.1" in caplog.text
        code, _, headers = _http("GET", base + f"?access={secret}")
        assert code == 200 and "HttpOnly" in headers["Set-Cookie"]
        cookie = {"Cookie": headers["Set-Cookie"].split(";", 1)[0]}
        st = json.loads(_http("GET", base + "api/state", headers=cookie)[1])  # the page's own requests
        video = base + st["rollouts"][0]["videos"]["wrist"].lstrip("/")
        assert _http("GET", video)[0] == 403 and _http("GET", video, headers=cookie)[0] == 200
        body = {"iteration": 0, "token": st["token"], "mode": "pick", "picked": [0, 1]}
        assert _http("POST", base + "api/submit", body)[0] == 403 and not core.pending_path(d).exists()
        assert _http("POST", base + "api/submit", body, headers={"X-PrefPI-Access": secret})[0] == 200
    finally:
        server.close()
    loopback = RankingServer("127.0.0.1", 0)
    try:  # on loopback no secret: whoever uses this machine; foreign Host names are refused
        assert loopback.secret is None and "access" not in loopback.url
        assert _http("GET", loopback.url + "api/state")[0] == 200
        assert _http("GET", loopback.url + "api/state", headers={"Host": "evil.example"})[0] == 403
    finally:
        loopback.close()


def test_two_tabs_submitting_at_once_the_first_valid_one_wins(tmp_path):
    d = fake_iteration(tmp_path / "iter_000")
    server = RankingServer("127.0.0.1", 0)
    try:
        server.show(_session(d))
        _wait_status(server, "ranking")
        st = json.loads(_http("GET", server.url + "api/state")[1])
        picks = [[0, 1], [1, 3], [3, 0], [0, 3]]
        results = [None] * len(picks)

        def submit(i):
            body = {"iteration": 0, "token": st["token"], "mode": "pick", "picked": picks[i]}
            results[i] = _http("POST", server.url + "api/submit", body)

        threads = [threading.Thread(target=submit, args=(i,)) for i in range(len(picks))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        codes = [r[0] for r in results]
        assert sorted(codes) == [200, 422, 422, 422], codes
        winner = picks[codes.index(200)]
        saved = json.loads(core.pending_path(d).read_text())
        assert saved["order"][:2] == winner  # what was written is the winner's, whole
        assert all("already submitted" in json.loads(r[1])["error"] for r in results if r[0] == 422)
        req = urllib.request.Request(server.url + "api/submit", data=b"{not json", method="POST",
                                     headers={"Content-Type": "application/json"})
        with pytest.raises(urllib.error.HTTPError) as bad:
            urllib.request.urlopen(req, timeout=5)
        assert bad.value.code == 422 and "not valid JSON" in json.loads(bad.value.read())["error"]
    finally:
        server.close()


def test_preference_configs_register_and_build(tmp_path, capsys):
    import draccus

    cfg = draccus.parse(Wrapper, args=["--preference.type=web", "--preference.port=0", "--preference.host=0.0.0.0",
                                       "--preference.timeout_s=5"])
    assert cfg.preference.type == "web" and cfg.preference.host == "0.0.0.0"
    src = cfg.preference.build()
    try:
        assert src.name == "web" and src.wants_video and not src.server.loopback_only
        assert re.match(r"http://[^/]+:\d+/\?access=[\w-]{20,}$", src.url)  # off loopback: the secret in the URL
        busy = src.server.port
        with pytest.raises(OSError, match="choose another --preference.port"):
            draccus.parse(Wrapper, args=["--preference.type=web", f"--preference.port={busy}",
                                         "--preference.host=0.0.0.0"]).preference.build()
    finally:
        src.close()
    cfg = draccus.parse(Wrapper, args=["--preference.type=terminal", "--preference.show_metrics=false"])
    assert cfg.preference.build().show_metrics is False
    with pytest.raises(Exception) as e:  # draccus wraps the config's ValueError
        draccus.parse(Wrapper, args=["--preference.type=web", "--preference.port=70000"])
    assert "`preference.port` must be in 0..65535" in str(e.value.__cause__ or e.value)


def test_rank_cli_resolves_dirs_and_refuses_ranked(tmp_path, capsys):
    from lerobot_prefpi.scripts import rank

    run = tmp_path / "run"
    fake_iteration(run / "iter_000", success=(True,), cams=(), render=False)
    fake_iteration(run / "iter_001", success=(True,), cams=(), render=False)
    (run / "iter_000" / "ranking.json").write_text('{"order": [0]}')
    assert rank.resolve_iteration_dir(run) == (run / "iter_001", 1)
    assert rank.resolve_iteration_dir(run / "iter_000") == (run / "iter_000", 0)
    with pytest.raises(FileNotFoundError, match="neither an iteration directory"):
        rank.resolve_iteration_dir(tmp_path)
    assert rank.main([str(run / "iter_000"), "--port=0"]) == 2
    assert "already ranked" in capsys.readouterr().err


# ---- a real browser -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    """Headless Debian Chromium through Selenium + chromedriver, fresh profile."""
    why = None
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        why = "selenium is not installed (bash scripts/install_browser.sh)"
    if why is None and not (os.access(CHROMIUM, os.X_OK) and os.access(CHROMEDRIVER, os.X_OK)):
        why = (f"{CHROMIUM} / {CHROMEDRIVER} missing "
               "(apt-get install chromium chromium-driver; scripts/install_browser.sh)")
    if why is not None:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"browser tests need a headless Chromium in CI: {why}")
        pytest.skip(why)
    profile = tempfile.mkdtemp(prefix="prefpi-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-dev-shm-usage",
                 "--autoplay-policy=no-user-gesture-required", "--window-size=1400,1000", f"--user-data-dir={profile}"):
        opts.add_argument(flag)
    drv = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    # Selenium waits for chromedriver without a limit by default: a browser that stops answering
    # (a loaded CI machine) must fail the test, not hang the run
    drv.command_executor.client_config.timeout = BROWSER_COMMAND_TIMEOUT_S
    drv.set_page_load_timeout(BROWSER_COMMAND_TIMEOUT_S / 2)
    drv.set_script_timeout(30)
    try:
        yield drv
    finally:
        drv.quit()
        shutil.rmtree(profile, ignore_errors=True)


def until(drv, script, timeout=60, *args):
    """Poll a JS expression (``return ...``) until truthy; returns its value."""
    t0, last = time.monotonic(), None
    while time.monotonic() - t0 < timeout:
        last = drv.execute_script(script, *args)
        if last:
            return last
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for: {script} (last value {last!r})")


VIDEO_DURATIONS = """return Array.from(document.querySelectorAll('#grid video')).map(v => [
    v.dataset.episode, v.dataset.view, v.readyState, v.duration, v.error && v.error.message])"""


def wait_videos_loaded(drv, n_expected):
    """Every video element of the grid has loaded metadata with a finite, non-zero duration."""
    def done():
        vids = drv.execute_script(VIDEO_DURATIONS)
        assert not [v for v in vids if v[4]], f"video errors: {[v for v in vids if v[4]]}"
        return len(vids) == n_expected and all(v[2] >= 1 and v[3] and v[3] > 0 and v[3] != float("inf") for v in vids)
    t0 = time.monotonic()
    while not done():
        assert time.monotonic() - t0 < 60, drv.execute_script(VIDEO_DURATIONS)
        time.sleep(0.2)
    return drv.execute_script(VIDEO_DURATIONS)


def served_url(proc: subprocess.Popen, pattern: str, lines: list[str]) -> str:
    """Read ``proc``'s output into ``lines`` until ``pattern`` matches (its group 1: the page's URL);
    the rest of the output keeps landing in ``lines`` from a background thread."""
    for line in proc.stdout:
        lines.append(line)
        m = re.search(pattern, line)
        if m:
            threading.Thread(target=lambda: [lines.append(x) for x in proc.stdout], daemon=True).start()
            return m.group(1)
    raise AssertionError("the process exited before serving the page:\n" + "".join(lines))


def click(drv, selector):
    drv.execute_script("document.querySelector(arguments[0]).click()", selector)


def text(drv, selector):
    return drv.execute_script("return document.querySelector(arguments[0]).textContent", selector)


def card(ep, inner=""):
    return f'#grid .card[data-episode="{ep}"] {inner}'.strip()


def message(drv):
    return drv.execute_script("const m = document.getElementById('message'); return [m.className, m.textContent]")


def test_page_in_chromium_standalone_rank_cli(browser, tmp_path):
    """``lerobot-prefpi-rank DIR``: videos of both cameras + render play, metrics hidden by default,
    marks/picks survive a reload, wrong count and stale iteration are refused on the page, compare
    and order mode work, and the accepted ranking lands in ranking.pending.json and --output."""
    d = fake_iteration(tmp_path / "iter_004")  # T T F T None
    out = tmp_path / "out.json"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    from importlib.metadata import entry_points

    (script,) = [e for e in entry_points(group="console_scripts") if e.name == "lerobot-prefpi-rank"]
    assert script.value == "lerobot_prefpi.scripts.rank:main"
    proc = subprocess.Popen([sys.executable, "-m", "lerobot_prefpi.scripts.rank", str(d), "--port=0",
                             f"--output={out}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: list[str] = []
    try:
        url = served_url(proc, r"rank iteration 4 \(5 rollouts\) at (http://127\.0\.0\.1:\d+/)", lines)
        drv = browser
        drv.get(url)
        vids = wait_videos_loaded(drv, 5 * 3)
        assert {(v[0], v[1]) for v in vids} == {(str(e), c) for e in range(5) for c in ("agentview", "wrist", "render")}
        assert drv.execute_script("return document.getElementById('title').textContent").startswith("Iteration 4")
        visible = "return getComputedStyle(document.querySelector(arguments[0])).display !== 'none'"
        assert not drv.execute_script(visible, card(0, ".metrics"))  # hidden: no anchoring
        click(drv, "#show-metrics")
        assert drv.execute_script(visible, card(0, ".metrics"))
        assert "max_height_grasped" in text(drv, card(1, ".metrics"))
        # 3 successful -> pick 2. Mark episode 4 (no detector) succeeded and episode 0 failed: still 3 -> 2.
        assert "no detector" in text(drv, card(4, ".verdict"))
        click(drv, card(4, ".mark-btn"))
        click(drv, card(0, ".mark-btn"))
        click(drv, card(0, ".pick-btn"))  # refused on the page: marked failed
        assert message(drv)[0] == "error" and "marked failed" in message(drv)[1]
        click(drv, card(3, ".pick-btn"))
        until(drv, "return document.body.dataset.draftSaved === '1'")
        assert "Preferred 1 / 2" in drv.execute_script("return document.getElementById('count').textContent")
        # submit with the wrong count: the server refuses, the page says why
        click(drv, "#submit")
        until(drv, "return document.getElementById('message').className === 'error' && "
                   "document.getElementById('message').textContent.includes('pick exactly 2')")
        # reload: marks, picks and the metrics toggle are kept (server-side draft)
        drv.refresh()
        wait_videos_loaded(drv, 15)
        assert drv.execute_script("return [...document.querySelectorAll('#grid .card.picked')]"
                                  ".map(c => c.dataset.episode)") == ["3"]
        assert drv.execute_script("return document.getElementById('show-metrics').checked")
        assert text(drv, card(0, ".verdict")) == "failed"
        assert drv.execute_script("return document.querySelector(arguments[0]).className",
                                  card(4, ".verdict")).endswith("marked")
        # compare two side by side
        click(drv, card(1, ".compare-btn"))
        click(drv, card(3, ".compare-btn"))
        until(drv, "return !document.getElementById('compare').hidden")
        cmp_vids = until(drv, "const v = [...document.querySelectorAll('#compare-body video')];"
                              "return v.length === 6 && v.every(x => x.duration > 0) && v.length")
        assert cmp_vids == 6
        click(drv, "#compare-close")
        # order mode: the picks lead; typing a rank moves a card
        click(drv, "#mode-order")
        drv.execute_script(f"const i = document.querySelector('{card(1, '.rank-input')}'); i.value = '1';"
                           "i.dispatchEvent(new Event('change'))")
        assert drv.execute_script("return S.order") == [1, 3, 0, 2, 4]
        click(drv, "#mode-pick")
        # a tab left open from an earlier session/iteration is refused
        click(drv, card(4, ".pick-btn"))
        until(drv, "return document.body.dataset.draftSaved === '1'")
        drv.execute_script("S.server.token = 'deadbeefdeadbeef'; document.getElementById('submit').click()")
        until(drv, "return document.getElementById('message').textContent.includes('reload the page')")
        assert not core.pending_path(d).exists() and proc.poll() is None
        drv.refresh()
        until(drv, "return document.querySelectorAll('#grid .card.picked').length === 2")
        click(drv, "#submit")
        until(drv, "return document.getElementById('message').className === 'ok'")
        assert proc.wait(timeout=30) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
    saved = json.loads(core.pending_path(d).read_text())
    assert saved["order"][:2] == [3, 4] and saved["iteration"] == 4 and saved["mode"] == "pick"
    assert saved["success_overrides"] == {"0": False, "4": True}
    assert json.loads(out.read_text())["order"] == saved["order"]
    ranking = Ranking.from_json(saved)
    success = {r.episode: r.success for r in read_rollouts(d)}
    assert select_top_successful(ranking, success, 0.4) == [3, 4]


# ---- the driver, end to end ----------------------------------------------------------------


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    from helpers import widowx_base_policy

    return widowx_base_policy(tmp_path_factory.mktemp("widowx"))


def test_driver_waits_for_the_page_and_uses_exactly_that_selection(browser, base, tmp_path):
    """``lerobot-prefpi-steer --preference.type=web`` on the WidowX sim: the driver records render
    frames, serves them, blocks until the person submits, then selects exactly their picks.

    The driver is the console script in its own process (as a person runs it), so a driver that
    stops making progress is stopped here with every thread's stack printed, never hangs the suite."""
    out = tmp_path / "run"
    args = [f"--policy.path={base}", "--env.type=prefpi_widowx", "--env.obs_type=state", "--env.episode_length=8",
            "--preference.type=web", "--preference.port=0", "--preference.timeout_s=240", "--iterations=1",
            "--rollouts=4", "--n_envs=2", "--train.steps=2", "--train.batch_size=4", "--progress=false",
            f"--output_dir={out}"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
           "WANDB_MODE": "disabled"}
    # -X faulthandler: SIGABRT (sent below if the driver is stuck) prints every thread's stack first
    proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "lerobot_prefpi.scripts.steer", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: list[str] = []
    try:
        url = served_url(proc, r"ranking page: (http://127\.0\.0\.1:\d+/)", lines)
        drv = browser
        drv.get(url)
        until(drv, "return document.querySelectorAll('#grid .card').length === 4", timeout=300)  # a busy machine
        vids = wait_videos_loaded(drv, 8)  # state-only policy: the WidowX views recorded for people
        assert {v[1] for v in vids} == {"side", "agentview"}
        assert (out / "iter_000" / "rollouts" / "ep_0003.render.npz").is_file()
        assert proc.poll() is None, "".join(lines)  # the driver is waiting
        # the tiny random policy never succeeds: the person marks 0, 1, 2 succeeded -> pick ceil(1.2) = 2
        for ep in (0, 1, 2):
            click(drv, card(ep, ".mark-btn"))
        click(drv, card(2, ".pick-btn"))
        click(drv, card(0, ".pick-btn"))
        click(drv, card(1, ".pick-btn"))  # one too many
        click(drv, "#submit")
        until(drv, "return document.getElementById('message').textContent.includes('pick exactly 2')")
        click(drv, card(1, ".pick-btn"))
        until(drv, "return document.body.dataset.draftSaved === '1'")
        drv.refresh()
        until(drv, "return document.querySelectorAll('#grid .card.picked').length === 2")
        assert drv.execute_script("return S.picked") == [2, 0]
        click(drv, "#submit")
        until(drv, "return document.getElementById('message').className === 'ok'")
        try:
            code = proc.wait(timeout=300)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)  # faulthandler prints the stuck driver's threads
            proc.wait(timeout=30)
            time.sleep(1)  # the reader thread drains the dump
            raise AssertionError("the driver did not finish after the submission:\n" + "".join(lines)) from None
        assert code == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    d = out / "iter_000"
    assert json.loads((d / "selection.json").read_text())["preferred"] == [2, 0]
    ranking = json.loads((d / "ranking.json").read_text())
    assert ranking["order"] == [2, 0, 1, 3] and ranking["source"] == "web"
    assert ranking["success_overrides"] == {"0": True, "1": True, "2": True}
    m = json.loads((d / "metrics.json").read_text())
    assert m["buffers"] == {"accumulated": 3, "preferred": 2}
    assert json.loads((out / "state.json").read_text())["phase"] == "done"
