"""``freezeframe bench lock``: the brightness step at camera switches on a real rig, four ways.

A host, simulated cameras with their seeded auto exposure and white balance
(``--sim-exposure-spread``), a geometry worker (the arc's known calibration) and a texture worker,
as processes. One shot with every camera on its own auto exposure, then ``cmd/camera-settings``
locks them all to the first camera's values (what the console's lock button sends) and a second
shot; each shot is rendered with the renderer's colour matching off and on. The figure is the
renderer's colour-match figure (``viewsynth.colormatch.brightness_jumps``: mean and max absolute
luma step at the frames where the nearest real camera changes, 0..255).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from bench.common import tool_options
from nodes.errors import UserError
from nodes.runtime import Node
from nodes.runtime.procs import (
    ProcessGroup,
    free_port,
    freezeframe_cmd,
    port_listening,
    wait_for,
)
from nodes.shoot import RigClient
from pipeline.render import render_shot
from pipeline.shotdir import ShotDir
from protocol.messages import SETTINGS_FIELDS, CameraSettings, CameraSettingsReply


@dataclass(frozen=True, kw_only=True)
class BenchLockConfig:
    """``freezeframe bench lock``."""

    cameras: int = 5
    size: tuple[int, int] = (480, 360)   # the cameras' image size (W, H), px
    frames: int = 60                     # virtual cameras of each render
    spread: float = 1.0                  # --sim-exposure-spread of every camera
    seed: int = 0
    timeout_s: float = 240.0             # per shot, trigger to textures
    data: str | None = None              # keep the rig's data here (default: a temporary folder)
    json: bool = False


def write_rig_calibration(data: Path, n: int, size_wh: tuple[int, int]) -> None:
    """The simulated arc's cameras as the rig's calibration (no structure from motion needed)."""
    from sim.scene import arc_rig, default_scene
    from viewsynth.camera import save_calibration

    save_calibration(data / "rig" / "calibration.json", arc_rig(n, image_size_wh=size_wh, scene=default_scene(0)),
                     units="m")


def wait_textured(shot_dir: ShotDir, timeout_s: float) -> list[str]:
    """The shot's geometry order once every camera of it has its textures; raises UserError after the timeout."""
    def done():
        if not shot_dir.geometry_json.exists():
            return None
        order = json.loads(shot_dir.geometry_json.read_text()).get("order", [])
        return order if order and all(shot_dir.has_textures(c) for c in order) else None

    found: list = []
    if not wait_for(lambda: found.append(done()) or found[-1], timeout_s, 0.5):
        raise UserError(f"shot {shot_dir.shot}: geometry and textures not in within {timeout_s:.0f} s", 1)
    return found[-1]


def lock_cameras(node: Node, cams: list[str], timeout_s: float = 15.0) -> dict:
    """Lock every camera to the first camera's values (its ``report``); returns ``{values, answers}``."""
    replies: dict[str, CameraSettingsReply] = {}
    node.subscribe(node.keys.settings_all, lambda m, k: replies.__setitem__((m.request_id, m.cam), m),
                   CameraSettingsReply)
    time.sleep(0.3)
    node.publish(node.keys.camera_settings, CameraSettings(node.id, "bench-report", "report", [cams[0]]))
    if not wait_for(lambda: ("bench-report", cams[0]) in replies, timeout_s):
        raise UserError(f"{cams[0]} did not report its exposure", 1)
    values = {f: float(replies[("bench-report", cams[0])].current[f]) for f in SETTINGS_FIELDS}
    node.publish(node.keys.camera_settings, CameraSettings(node.id, "bench-lock", "lock", [], **values))
    if not wait_for(lambda: all(("bench-lock", c) in replies for c in cams), timeout_s):
        raise UserError(f"no lock answer from {[c for c in cams if ('bench-lock', c) not in replies]}", 1)
    return {"values": values, "applied": {c: replies[("bench-lock", c)].applied for c in cams}}


def shot_steps(shot_dir: ShotDir, frames: int) -> dict:
    """Render the shot with colour matching off and on (into a scratch folder): the brightness steps of each."""
    out = {}
    for match in (False, True):
        with tempfile.TemporaryDirectory(prefix="ff-bench-lock-") as tmp:
            res = render_shot(shot_dir.root, n_frames=frames, colour_match=match, output=Path(tmp) / "v.mp4")
        out["colour_match_on" if match else "colour_match_off"] = {
            k: round(v, 3) for k, v in res["brightness_steps"].items()}
    return out


def bench_lock(config: BenchLockConfig, log=print) -> dict:
    """Run the rig, take the unlocked and the locked shot; ``{"lock_off": {...}, "lock_on": {...}, "lock": ...}``."""
    with tempfile.TemporaryDirectory(prefix="ff-bench-lock-rig-") as scratch:
        data = Path(config.data or scratch) / "data"
        write_rig_calibration(data, config.cameras, tuple(config.size))
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        procs = ProcessGroup(Path(config.data or scratch) / "logs")
        common = ["--connect", endpoint, "--data", str(data)]
        try:
            procs.start("host", freezeframe_cmd("host", "--listen", endpoint, "--data", str(data)))
            if not wait_for(lambda: port_listening(endpoint), 30):
                raise UserError(f"the host did not listen on {endpoint}:\n{procs.log_tail('host')}", 1)
            for i in range(config.cameras):
                procs.start(f"cam{i:02d}", freezeframe_cmd(
                    "camera", "--connect", endpoint, "--data", str(data.parent / f"cam{i:02d}"), "--source", "sim",
                    "--sim-index", str(i), "--sim-cameras", str(config.cameras), "--sim-seed", str(config.seed),
                    "--sim-size", *map(str, config.size), "--resync-s", "2",
                    "--sim-exposure-spread", repr(float(config.spread))))
            procs.start("geometry", freezeframe_cmd("geometry", *common, "--id", "geometry"))
            procs.start("texture", freezeframe_cmd("texture", *common, "--id", "texture-1", "--segmenter", "geometry",
                                                   "--geometry-wait-s", "120"))
            with Node(tool_options(endpoint, data, "bench-lock"), "tool") as node:
                client = RigClient(node)
                if not client.wait_synced(config.cameras, 90):
                    raise UserError(f"cameras not synchronised:\n{procs.log_tail('cam00')}", 1)
                cams = sorted(client.synced)
                time.sleep(2.0)  # the workers' subscriptions
                out: dict = {"cameras": cams, "spread": config.spread}
                for name in ("lock_off", "lock_on"):
                    if name == "lock_on":
                        out["lock"] = lock_cameras(node, cams)
                        log(f"locked to {cams[0]}: {out['lock']['values']}")
                    rid = client.request()
                    shoot = client.wait_shot(rid, 15)
                    if shoot is None or client.wait_ready(shoot.shot, 60) is None:
                        raise UserError(f"no shot:\n{procs.log_tail('host')}", 1)
                    shot_dir = ShotDir.of(data, shoot.shot)
                    wait_textured(shot_dir, config.timeout_s)
                    out[name] = {"shot": shoot.shot, **shot_steps(shot_dir, config.frames)}
                    log(f"{name}: shot {shoot.shot} rendered twice")
                return out
        finally:
            procs.stop_all()


def main(config: BenchLockConfig) -> int:
    res = bench_lock(config, log=(lambda s: None) if config.json else print)
    if config.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"\nbrightness step at camera switches (mean / max luma, 0..255), {len(res['cameras'])} cameras, "
          f"exposure spread {res['spread']:g}")
    print(f"{'exposure lock':14s} {'colour match':13s} {'switch mean':>11s} {'switch max':>10s} {'elsewhere':>10s}")
    for lock in ("lock_off", "lock_on"):
        for match in ("colour_match_off", "colour_match_on"):
            s = res[lock][match]
            print(f"{lock[5:]:14s} {match[13:]:13s} {s['switch_mean']:11.2f} {s['switch_max']:10.2f} "
                  f"{s['other_median']:10.2f}")
    return 0
