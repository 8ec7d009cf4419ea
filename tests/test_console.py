"""Tier 3: the operator console (``/console``) in headless Chromium against a real rig.

One rig for the module, with the security set-up on (``freezeframe security init``: TLS, a
password per user, the router's ACL): the web gateway, a host, three simulated cameras (320x240,
each with its seeded exposure offset, ``--sim-exposure-spread 1``), one browser camera (Chromium's
fake device) and the workers (geometry with the rig's known calibration, one texture worker, a
renderer making GIF and WebP too, 30 frames). The console refuses a wrong operator password and
takes the right one, lists the four cameras with their sync figures, locks
their exposure (each camera answers what it applied; the browser's fake device cannot), shoots
(a video that plays in the console), serves GIF, WebP, a re-render and the shot folder, and says
clearly what went wrong for a shoot while a shot runs and a re-render of a shot without textures.
Screenshots of each state go to /tmp/console/ (and the test's tmp dir).
"""

from __future__ import annotations

import io
import json
import shutil
import ssl
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import pytest

from nodes.runtime import Node, NodeOptions
from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd, wait_for
from nodes.security import write_rig_security
from tests.test_web import CHROMEDRIVER, CHROMIUM, _skip_reason, wait_port

pytestmark = pytest.mark.process

SIM_CAMERAS = 3
SHOTS_DIR = Path("/tmp/console")
CHROME_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--ignore-certificate-errors",
                "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
                "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                "--disable-backgrounding-occluded-windows", "--autoplay-policy=no-user-gesture-required",
                "--window-size=1280,1500"]


def chrome():
    import tempfile

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in CHROME_FLAGS:
        opts.add_argument(flag)
    opts.add_argument("--user-data-dir=" + tempfile.mkdtemp(prefix="ff-console-chrome-"))
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


class Browser:
    """The camera page and the console, one window each."""

    def __init__(self, driver, screens: Path):
        self.d, self.screens, self.handles, self.count = driver, screens, {}, 0

    def open(self, name: str, url: str) -> None:
        if self.handles:
            self.d.switch_to.new_window("window")
        self.handles[name] = self.d.current_window_handle
        self.d.get(url)

    def js(self, name: str, script: str):
        self.d.switch_to.window(self.handles[name])
        return self.d.execute_script(script)

    def ffc(self):
        return self.js("console", "return window.ffc ? {authed: ffc.authed, state: ffc.state, notices: ffc.notices, "
                                  "gallery: ffc.gallery, token: ffc.token} : {}")

    def click(self, element_id: str) -> None:
        self.js("console", f"document.getElementById({element_id!r}).click()")

    def notices(self) -> list[str]:
        return [n["text"] for n in self.ffc().get("notices", [])]

    def wait_notice(self, pattern: str, timeout_s: float) -> str | None:
        found = []
        wait_for(lambda: found.extend(t for t in self.notices() if pattern in t) or found, timeout_s, 0.2)
        return found[0] if found else None

    def shot(self, label: str, element_id: str | None = None) -> Path:
        self.d.switch_to.window(self.handles["console"])
        if element_id:
            self.d.execute_script(f"document.getElementById({element_id!r}).scrollIntoView()")
        else:
            self.d.execute_script("window.scrollTo(0, 0)")
        self.count += 1
        path = self.screens / f"{self.count:02d}-{label}.png"
        self.d.save_screenshot(str(path))
        SHOTS_DIR.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, SHOTS_DIR / path.name)
        return path


def tiles(b: Browser) -> dict[str, dict]:
    state = b.ffc().get("state") or {}
    return {t["cam"]: t for t in state.get("cameras", [])}


def fetch(url: str) -> bytes:
    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    with urllib.request.urlopen(url, context=ctx, timeout=60) as r:
        return r.read()


def write_rig_calibration(data: Path) -> None:
    """The simulated arc's cameras as the rig's calibration (the geometry worker skips structure from motion)."""
    from sim.scene import arc_rig, default_scene
    from viewsynth.camera import save_calibration

    cams = arc_rig(SIM_CAMERAS, image_size_wh=(320, 240), scene=default_scene(0))
    save_calibration(data / "rig" / "calibration.json", cams, units="m")


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("console")
    data, screens = tmp / "data", tmp / "screens"
    screens.mkdir()
    for old in SHOTS_DIR.glob("*.png"):
        old.unlink()
    write_rig_calibration(data)
    port = free_port()
    sec = write_rig_security(tmp / "security", "rig", [f"cam{i:02d}" for i in range(SIM_CAMERAS)], port=port)
    endpoint = f"tls/localhost:{port}"
    web_port = free_port()
    url = f"https://127.0.0.1:{web_port}/"
    procs = ProcessGroup(tmp / "logs")
    worker = ["--zenoh-config", str(sec.role_configs["worker"]), "--connect", endpoint, "--data", str(data)]
    procs.start("host", freezeframe_cmd("host", "--zenoh-config", str(sec.host_config), "--listen",
                                        f"tls/127.0.0.1:{port}", "--data", str(data), "--frame-timeout-s", "6"))
    assert wait_port(port, 20), procs.log_tail("host")
    procs.start("web", freezeframe_cmd("web", "--zenoh-config", str(sec.role_configs["web"]), "--connect", endpoint,
                                       "--data", str(data), "--host", "127.0.0.1", "--port", str(web_port), "--no-qr",
                                       "--resync-s", "2", "--width", "640", "--height", "480"))
    for i in range(SIM_CAMERAS):
        cam = f"cam{i:02d}"
        procs.start(cam, freezeframe_cmd(
            "camera", "--zenoh-config", str(sec.camera_configs[cam]), "--connect", endpoint, "--id", cam,
            "--data", str(tmp / cam), "--source", "sim", "--sim-index", str(i), "--sim-cameras", str(SIM_CAMERAS),
            "--sim-size", "320", "240", "--resync-s", "2", "--sim-exposure-spread", "1"))
    procs.start("geometry", freezeframe_cmd("geometry", *worker, "--id", "geometry"))
    procs.start("texture", freezeframe_cmd("texture", *worker, "--id", "texture-1", "--segmenter", "geometry",
                                           "--geometry-wait-s", "120"))
    procs.start("renderer", freezeframe_cmd("renderer", *worker, "--id", "renderer", "--frames", "30", "--gif",
                                            "--webp"))
    driver = None
    try:
        assert wait_port(web_port, 30), procs.log_tail("web")
        driver = chrome()
        b = Browser(driver, screens)
        b.open("camera", url)
        b.open("console", url + "console")
        options = NodeOptions(connect=(endpoint,), zenoh_config=str(sec.role_configs["operator"]),
                              node_id="console-test", data=str(data))
        with Node(options, "tool") as node:
            ids = {"geometry": "geometry", "texture": "texture-1", "renderer": "renderer"}
            assert wait_for(lambda: all(ids[r] in node.alive(r) for r in ids), 60), procs.log_tail("renderer")
            yield {"procs": procs, "browser": b, "data": data, "node": node, "url": url, "tmp": tmp,
                   "password": sec.users["operator"]}
    finally:
        if driver is not None:
            driver.quit()
        procs.stop_all()
        for p in (tmp / "logs").glob("*.log"):
            shutil.copy(p, SHOTS_DIR / p.name) if SHOTS_DIR.is_dir() else None


def logs(rig, *names: str) -> str:
    return "\n".join(f"--- {n}\n" + rig["procs"].log_tail(n, 40) for n in names)


# -- the tests --------------------------------------------------------------------------

def test_the_console_asks_the_operator_password_and_refuses_a_wrong_one(rig):
    b = rig["browser"]
    assert wait_for(lambda: b.js("console", "return !!(window.ffc && ffc.welcome)"), 30), b.ffc()
    assert b.js("console", "return [ffc.welcome.auth_needed, ffc.authed, document.getElementById('login').hidden, "
                           "document.getElementById('controls').hidden]") == [True, False, False, True]
    b.shot("login")

    def log_in(password: str) -> None:
        b.js("console", f"document.getElementById('password').value = {password!r}; "
                        "document.getElementById('loginbutton').click()")

    log_in("not-the-operator-password")
    assert wait_for(lambda: b.js("console", "return !document.getElementById('loginerror').hidden"), 20)
    text = b.js("console", "return document.getElementById('loginerror').textContent")
    assert "wrong operator password" in text and not b.ffc()["authed"], text
    b.shot("wrong-password")
    log_in(rig["password"])
    assert wait_for(lambda: b.ffc().get("authed"), 20), b.notices()
    assert b.js("console", "return [document.getElementById('login').hidden, "
                           "document.getElementById('controls').hidden]") == [True, False]
    # the thumbnails and files need the login's token
    with pytest.raises(urllib.error.HTTPError, match="403"):
        fetch(rig["url"] + "console/thumb/cam00.jpg?t=forged")
    # the phone page has no console controls
    assert b.js("camera", "return ['shoot', 'lock', 'gallery'].map(id => document.getElementById(id))") == \
        [None, None, None]


def test_console_lists_every_camera_with_sync_figures(rig):
    b = rig["browser"]

    def all_four():
        t = tiles(b)
        return len(t) == SIM_CAMERAS + 1 and all(x["state"] == "ready" and x["offset_ms"] is not None
                                                 and x["previews"] > 0 for x in t.values())

    assert wait_for(all_four, 90, 0.5), (tiles(b), logs(rig, "web", "host"))
    t = tiles(b)
    assert sorted(t) == ["cam00", "cam01", "cam02", "web-1"]
    assert [t[c]["place"] for c in ["cam00", "cam01", "cam02", "web-1"]] == [1, 2, 3, 4]
    for tile in t.values():
        assert tile["uncertainty_ms"] > 0 and tile["delay_ms"] >= 0, tile
        assert tile["last_seen_s"] < 10, tile
    assert t["web-1"]["browser"] and not t["cam00"]["browser"]
    # the thumbnails are real images in the page (the browser camera's too)
    loaded = b.js("console", "return [...document.querySelectorAll('.tile img')].map(i => i.naturalWidth)")
    assert len(loaded) == 4 and all(w > 0 for w in loaded), loaded
    b.shot("cameras")


def test_lock_reaches_every_camera_and_each_says_what_it_applied(rig):
    b = rig["browser"]
    assert wait_for(lambda: tiles(b).get("cam00", {}).get("settings"), 20), tiles(b)  # the values in use, reported
    before = {c: t["settings"]["current"].get("exposure_us") for c, t in tiles(b).items() if not t["browser"]}
    assert len(set(before.values())) == SIM_CAMERAS, before  # each simulated camera has its own auto exposure
    b.click("lock")
    assert b.wait_notice("lock sent to every camera", 10), b.notices()

    def answered():
        t = tiles(b)
        return len(t) == 4 and all((x["settings"] or {}).get("mode") == "lock" for x in t.values())

    assert wait_for(answered, 20, 0.3), (tiles(b), logs(rig, "web", "cam01"))
    t = tiles(b)
    ref = t["cam00"]["settings"]["applied"]
    for cam in ("cam00", "cam01", "cam02"):
        s = t[cam]["settings"]
        assert s["locked"] and s["applied"] == ref and not s["unsupported"], (cam, s)
        assert s["current"] == ref, (cam, s)
    web = t["web-1"]["settings"]
    # Chromium's fake camera offers no manual exposure: the page says so for every field
    assert sorted(web["unsupported"]) == ["exposure_us", "iso", "wb_kelvin"] and not web["locked"], web
    assert b.wait_notice("web-1 could not lock", 10), b.notices()
    text = b.js("console", "return document.querySelector('.tile[data-cam=\"web-1\"]').textContent")
    assert "cannot" in text and "exposure_us" in text, text
    b.shot("locked")


def test_shoot_makes_a_video_that_plays_in_the_console(rig):
    b, data = rig["browser"], rig["data"]
    b.click("shoot")
    assert wait_for(lambda: b.js("console", "return document.getElementById('countdown').textContent") in "21", 3, 0.1)
    b.shot("countdown")
    assert wait_for(lambda: (b.ffc()["state"]["shot"]["state"] in ("capturing", "processing")), 15, 0.1), \
        (b.ffc()["state"]["shot"], logs(rig, "web", "host"))
    b.click("shoot")  # a second shoot while the first runs: refused, and said so
    refusal = b.wait_notice("a shot is already running", 10)
    assert refusal and "wait for its video" in refusal, b.notices()
    b.shot("progress-and-refusal")

    assert wait_for(lambda: b.ffc()["state"]["shot"]["state"] == "done", 240, 0.5), \
        (b.ffc()["state"]["shot"], logs(rig, "host", "geometry", "texture", "renderer"))
    shot = b.ffc()["state"]["shot"]
    assert shot["frames"] == [4, 4] and shot["rendering"] == [30, 30], shot
    assert shot["geometry"] == "done" and shot["textures"][1] == SIM_CAMERAS, shot

    def playing():
        s = b.js("console", "const v = document.getElementById('resultvideo'); return [v.readyState, v.currentTime]")
        time.sleep(0.5)
        s2 = b.js("console", "const v = document.getElementById('resultvideo'); return [v.readyState, v.currentTime]")
        return s[0] >= 3 and s2[1] != s[1]

    assert wait_for(playing, 30, 0.2), b.js("console", "const v = document.getElementById('resultvideo'); "
                                                       "return [v.readyState, v.currentTime, v.error && v.error.code, v.src]")
    b.shot("video", "shotsection")
    # the lock is in each frame's evidence
    shot_dir = data / "shots" / shot["shot"]
    for cam in ("cam00", "cam01", "cam02", "web-1"):
        ev = json.loads((shot_dir / "frames" / f"{cam}.json").read_text())
        settings = ev["extra"]["camera_settings"]
        assert settings["locked"] == (cam != "web-1"), (cam, settings)
    rig["shot"] = shot["shot"]


def test_gallery_downloads_gif_webp_zip_and_a_rerender(rig):
    from PIL import Image

    b, shot = rig["browser"], rig.get("shot")
    if shot is None:
        pytest.skip("needs the shot of the previous test")
    b.js("console", "document.getElementById('refresh').click()")
    assert wait_for(lambda: any(s["shot"] == shot and "bullet_time.webp" in s["files"]
                                for s in b.ffc().get("gallery", [])), 20, 0.3), b.ffc().get("gallery")
    hrefs = b.js("console", f"return [...document.querySelectorAll('.shot[data-shot=\"{shot}\"] a.download')]"
                            ".map(a => [a.textContent, a.href])")
    links = dict(hrefs)
    for label in ("GIF", "WebP"):
        img = Image.open(io.BytesIO(fetch(links[label])))
        assert img.n_frames > 1, (label, img.n_frames)
    assert fetch(links["mp4"])[4:8] == b"ftyp"
    with zipfile.ZipFile(io.BytesIO(fetch(links["shot folder (zip)"]))) as z:
        names = z.namelist()
    assert f"{shot}/frames/cam00.jpg" in names and f"{shot}/bullet_time.mp4" in names, names
    entry = next(s for s in b.ffc()["gallery"] if s["shot"] == shot)
    assert entry["report"]["stages_s"]["rendering"] > 0 and entry["report"]["sync_spread_ms"] is not None, entry
    b.shot("gallery", "gallerysection")

    # re-render: a 1 s path at double speed, sine easing, boomerang too, without shooting again
    b.js("console", f"""const f = document.querySelector('.shot[data-shot="{shot}"] form');
        f.duration_s.value = 1; f.speed.value = 2; f.easing.value = 'sine'; f.boomerang.checked = true;
        f.querySelector('button').click();""")
    done = b.wait_notice("done:", 120)
    assert done and "boomerang_gif" in done, (b.notices(), logs(rig, "renderer"))
    rid = done.split("re-render ", 1)[1].split(":", 1)[0]
    assert wait_for(lambda: any(rid in s["renders"] for s in b.ffc().get("gallery", []) if s["shot"] == shot), 20, 0.3)
    render = json.loads((rig["data"] / "shots" / shot / "renders" / rid / "render.json").read_text())
    assert render["frame_count"] == 30 and render["fps"] == 60.0 and render["request"]["easing"] == "sine", render
    links = dict(b.js("console", f"return [...document.querySelectorAll('.shot[data-shot=\"{shot}\"] a.download')]"
                                 ".map(a => [a.textContent, a.href])"))
    forth = Image.open(io.BytesIO(fetch(links[f"renders/{rid}/GIF"]))).n_frames
    back = Image.open(io.BytesIO(fetch(links[f"renders/{rid}/boomerang GIF"]))).n_frames
    assert back > forth > 1, (forth, back)  # forth and back
    b.shot("rerendered", "gallerysection")


def test_rerender_of_a_shot_whose_textures_are_gone_is_a_clear_error(rig):
    b, shot = rig["browser"], rig.get("shot")
    if shot is None:
        pytest.skip("needs the shot of the shoot test")
    shot_dir = rig["data"] / "shots" / shot
    video = (shot_dir / "bullet_time.mp4").read_bytes()
    shutil.rmtree(shot_dir / "textures")
    b.js("console", f"document.querySelector('.shot[data-shot=\"{shot}\"] form button').click()")
    err = b.wait_notice("cannot re-render", 60)
    assert err and "textures are gone" in err, (b.notices(), logs(rig, "renderer"))
    assert b.js("console", "return document.getElementById('notice').className") == "notice error"
    assert (shot_dir / "bullet_time.mp4").read_bytes() == video  # nothing lost
    b.shot("rerender-refused")


def test_thumbnails_stop_when_the_console_closes(rig):
    b, node = rig["browser"], rig["node"]
    counts: dict[str, int] = {}
    sub = node.subscribe(node.keys.preview_all, lambda m, k: counts.__setitem__(m.cam, counts.get(m.cam, 0) + 1))
    assert wait_for(lambda: len(counts) == 4, 10, 0.2), counts  # browser camera included
    b.js("console", "window.location = 'about:blank'")
    time.sleep(12)  # the lease (10 s) runs out; the console's close stops them even sooner
    counts.clear()
    time.sleep(4)
    sub.undeclare()
    assert counts == {}, counts
