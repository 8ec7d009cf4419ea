"""The operator console's rig side: a second Zenoh session, as the ``operator`` user.

With the rig's security on (the gateway runs with a ``--zenoh-config`` naming a user), the console
opens that session only with the password the operator types (the router checks it, and its ACL
what the operator may do); without security it opens a plain one. Through it the console watches
the cameras (liveliness, ``sync/*``, ``preview/*``, ``settings/*``) and the shot
(``cmd/shoot``, ``shot/*/status|ready|result``), renews the cameras' thumbnail lease while a
console page is open, and publishes ``cmd/camera-settings``, ``cmd/shoot-request`` and
``cmd/render-request``; it lists the store (``store-list``) and fetches its files.

Like the gateway, the event loop owns this state: Zenoh callbacks hand over with ``gw._soon``, and
blocking Zenoh calls run on the console's own thread (``_op``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import json
import logging
import os
import secrets
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from nodes.runtime import Node, NodeStartError
from nodes.web import console_state as cs
from protocol.errors import ProtocolError
from protocol.messages import (
    SETTINGS_FIELDS,
    CameraSettings,
    CameraSettingsReply,
    ClockReport,
    ConsoleNotice,
    Preview,
    PreviewRequest,
    RenderRequest,
    Result,
    Shoot,
    ShootRequest,
    ShotReady,
    Status,
    StoreListing,
    StoreListRequest,
    decode,
    encode,
)

LEASE_MS = 10_000            # the thumbnail lease the console asks for ...
LEASE_RENEW_S = 3.0          # ... and renews this often while a page is open
PREVIEW_INTERVAL_MS = 1000
PREVIEW_WIDTH_PX = 240
LOCK_ANSWER_S = 5.0          # cameras that have not answered a lock by then are named
UNKNOWN_GRACE_S = 3.0        # a settings answer from a camera not (yet) live is ignored after this

log = logging.getLogger("web.console")


def security_user(zenoh_config: str | None) -> str | None:
    """The user name of the gateway's Zenoh config (``transport/auth/usrpwd/user``), None without security."""
    if not zenoh_config:
        return None
    try:
        conf = json.loads(Path(zenoh_config).read_text())
    except (OSError, ValueError):
        return None
    return ((conf.get("transport") or {}).get("auth") or {}).get("usrpwd", {}).get("user")


class Console:
    """The console's rig state and actions (``gw`` the ``Gateway``; ``notify(ws, ConsoleNotice)`` sends to a page)."""

    def __init__(self, gw):
        self.gw = gw
        self.node: Node | None = None
        self.auth_needed = security_user(gw.config.zenoh_config) is not None
        self.tokens: set[str] = set()
        self.pages: set = set()                       # authed page connections
        self.tiles: dict[str, cs.Tile] = {}
        self.progress = cs.ShotProgress()
        self.geometry_order: list[str] = []
        self.ids = itertools.count(1)
        self._op = ThreadPoolExecutor(max_workers=1, thread_name_prefix="console")
        self._lease_task: asyncio.Task | None = None
        self._opening: asyncio.Lock | None = None
        self._password: str | None = None

    # -- the operator session -------------------------------------------------------------
    def _operator_config(self, password: str | None):
        """The gateway's node options for a second session: as ``operator`` with ``password`` under security."""
        cfg = self.gw.config
        cfg = dataclasses.replace(cfg, node_id=f"{self.gw.node_id}-console"[:64], rerun=("off",))
        if not self.auth_needed:
            return cfg, None
        conf = json.loads(Path(cfg.zenoh_config).read_text())
        conf["transport"]["auth"]["usrpwd"] = {"user": "operator", "password": password}
        fd, tmp = tempfile.mkstemp(prefix=".operator-", suffix=".json5", dir=self.gw.data_dir)
        with os.fdopen(fd, "w") as f:  # 0600 by mkstemp; removed once the session is open
            json.dump(conf, f)
        return dataclasses.replace(cfg, zenoh_config=tmp), tmp

    def _open(self, password: str | None) -> Node:
        """(Console thread) Open the operator's session and subscribe; raises NodeStartError."""
        cfg, tmp = self._operator_config(password)
        node = Node(cfg, "tool")
        try:
            node.__enter__()
        finally:
            if tmp:
                Path(tmp).unlink(missing_ok=True)
        keys, soon = node.keys, self.gw._soon
        node.watch_liveliness(keys.alive_all("camera"), lambda k, alive: soon(self._on_alive, k, alive))
        node.subscribe(keys.sync_all, lambda m, k: soon(self._on_sync, m), ClockReport)
        node.subscribe(keys.preview_all, lambda m, k: soon(self._on_preview, m), Preview)
        node.subscribe(keys.settings_all, lambda m, k: soon(self._on_settings, m, k), CameraSettingsReply)
        node.subscribe(keys.shoot, lambda m, k: soon(self._on_shoot, m), Shoot)
        node.subscribe(keys.status_all, lambda m, k: soon(self._on_status, m), Status)
        node.subscribe(keys.ready_all, lambda m, k: soon(cs.on_ready, self.progress, m), ShotReady)
        node.subscribe(keys.result_all, lambda m, k: soon(self._on_result, m), Result)
        node.announce()
        # every camera's values in use now, so a lock can take them from the reference camera
        node.publish(keys.camera_settings, CameraSettings(node.id, f"report-{next(self.ids)}", "report"))
        return node

    async def login(self, password: str | None) -> tuple[bool, str]:
        """Open the operator session (once); (ok, message). A wrong password fails at the router."""
        if self._opening is None:
            self._opening = asyncio.Lock()
        async with self._opening:
            if self.node is not None:
                if self.auth_needed and password != self._password:
                    await asyncio.sleep(1.0)  # no quick guessing
                    return False, "wrong operator password"
                return True, ""
            loop = asyncio.get_running_loop()
            try:
                self.node = await loop.run_in_executor(self._op, self._open, password)
            except NodeStartError as exc:
                await asyncio.sleep(1.0)
                if self.auth_needed:
                    log.warning("console login refused: %s", exc)
                    return False, ("wrong operator password (the rig's router refused the operator's session; "
                                   "the password is in security init's users.txt)")
                return False, f"the console cannot reach the rig: {exc}"
            self._password = password
            self._lease_task = loop.create_task(self._lease_loop())
            log.info("console: operator session %s open", self.node.id)
            return True, ""

    def new_token(self) -> str:
        token = secrets.token_urlsafe(18)
        self.tokens.add(token)
        return token

    def check_token(self, token: str) -> bool:
        return any(secrets.compare_digest(token, t) for t in self.tokens)

    def close(self) -> None:
        """(Main thread) Stop the lease and close the operator's session."""
        node, self.node = self.node, None
        if self._lease_task is not None:
            self.gw.server.loop.call_soon_threadsafe(self._lease_task.cancel)
        if node is not None:
            try:
                node.publish(node.keys.preview_request, PreviewRequest(node.id, 0))
            finally:
                node.__exit__(None, None, None)
        self._op.shutdown(wait=False)

    def _publish(self, key: str, msg) -> asyncio.Future:
        node = self.node
        return asyncio.get_running_loop().run_in_executor(self._op, node.publish, key, msg)

    async def _lease_loop(self) -> None:
        """Keep the thumbnails coming while a page is open; stop them at once when the last closes."""
        leased = False
        while self.node is not None:
            node = self.node
            if self.pages:
                await self._publish(node.keys.preview_request,
                                    PreviewRequest(node.id, LEASE_MS, PREVIEW_INTERVAL_MS, PREVIEW_WIDTH_PX))
                leased = True
            elif leased:
                await self._publish(node.keys.preview_request, PreviewRequest(node.id, 0))
                leased = False
            await asyncio.sleep(LEASE_RENEW_S if self.pages else 0.5)

    # -- the rig's messages (on the loop) ---------------------------------------------------
    def _tile(self, cam: str) -> cs.Tile:
        t = self.tiles.get(cam)
        if t is None:
            t = self.tiles[cam] = cs.Tile(cam)
        t.last_seen_mono = time.monotonic()
        return t

    def _on_alive(self, key: str, alive: bool) -> None:
        t = self._tile(key.rsplit("/", 1)[-1])
        t.alive = alive
        if not alive:
            t.sync = None
        elif self.node is not None:  # a camera that joined: its values, and the lease at once
            node = self.node
            self._op.submit(node.publish, node.keys.camera_settings,
                            CameraSettings(node.id, f"report-{next(self.ids)}", "report", [t.cam]))

    def _on_sync(self, msg: ClockReport) -> None:
        self._tile(msg.cam).sync = msg

    def _on_preview(self, msg: Preview) -> None:
        t = self._tile(msg.cam)
        t.preview, t.preview_count = msg.jpeg, t.preview_count + 1

    def _on_settings(self, msg: CameraSettingsReply, key: str) -> None:
        cam = key.rsplit("/", 1)[-1]
        if cam != msg.cam:
            self._unknown_settings(msg, key)
            return
        if cam not in self.tiles or not self.tiles[cam].alive:
            # an answer may overtake the camera's liveliness: it counts once that comes, within the grace
            asyncio.get_running_loop().call_later(UNKNOWN_GRACE_S, self._check_known, msg, key)
            return
        t = self._tile(cam)
        t.settings = msg
        if msg.mode == "lock" and msg.unsupported:
            self.broadcast(ConsoleNotice("warning", f"{cam} could not lock {', '.join(sorted(msg.unsupported))}: "
                                                    + "; ".join(sorted(set(msg.unsupported.values())))))

    def _check_known(self, msg: CameraSettingsReply, key: str) -> None:
        t = self.tiles.get(msg.cam)
        if t is not None and t.alive:
            if t.settings is None:
                t.settings = msg
            return
        self._unknown_settings(msg, key)

    def _unknown_settings(self, msg: CameraSettingsReply, key: str) -> None:
        text = f"camera settings from an unknown camera {msg.cam!r} (on {key}) ignored: not a live camera of this rig"
        log.warning(text)
        self.broadcast(ConsoleNotice("warning", text))

    def _on_shoot(self, msg: Shoot) -> None:
        cs.on_shoot(self.progress, msg)

    def _on_status(self, msg: Status) -> None:
        if msg.stage == "rerender":
            if msg.error or msg.done == msg.total:  # the outcome of a re-render, not its progress
                self.broadcast(ConsoleNotice("error" if msg.error else "info", f"shot {msg.shot}, re-render {msg.message}"))
            return
        cs.on_status(self.progress, msg)

    def _on_result(self, msg: Result) -> None:
        p = self.progress
        if msg.shot != p.shot:
            return
        if not msg.ok:
            p.state, p.message = "failed", f"the render failed: {msg.error}"
            p.errors.append(p.message)
            return
        p.state, p.rendering = "done", (msg.frame_count, msg.frame_count)
        p.video_url = f"/console/files/{msg.shot}/bullet_time.mp4"
        p.message = f"shot {msg.shot}: bullet-time video ready ({msg.frame_count} frames)"
        asyncio.get_running_loop().create_task(self._learn_order(msg.shot))

    async def _learn_order(self, shot: str) -> None:
        """The sweep order of the shot's geometry (the tiles' places)."""
        data = await self.fetch(shot, "geometry.json")
        try:
            self.geometry_order = list(json.loads(data or b"{}").get("order", []))
        except ValueError:
            pass

    # -- for the pages ------------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        for ws in list(self.pages):
            self.gw.send(ws, msg)

    def camera_tiles(self) -> list[dict]:
        now, host_now = time.monotonic(), self.gw.host_now_ns()
        live = [c for c, t in self.tiles.items() if t.alive or t.sync is not None or now - t.last_seen_mono < 600]
        order = cs.sweep_order(live, self.geometry_order)
        return [cs.tile_dict(self.tiles[c], i + 1, len(order), self.progress, host_now, now) for i, c in enumerate(order)]

    def rig_up(self) -> bool:
        """The operator's session is open and the gateway reaches the host."""
        return self.node is not None and self.gw.rig_up

    async def lock(self, mode: str, reference: str) -> ConsoleNotice:
        """Lock every camera to the reference camera's exposure and white balance (or unlock them)."""
        node = self.node
        live = [c for c, t in self.tiles.items() if t.alive]
        if node is None:
            return ConsoleNotice("error", "the console is not connected to the rig")
        if reference and reference not in live:
            return ConsoleNotice("error", f"unknown camera {reference!r}: not a live camera of this rig "
                                          f"(cameras: {', '.join(sorted(live, key=cs.natural_key)) or 'none'})")
        rid = f"lock-{next(self.ids)}"
        if mode == "unlock":
            await self._publish(node.keys.camera_settings, CameraSettings(node.id, rid, "unlock"))
            return ConsoleNotice("info", f"unlock sent to every camera ({len(live)} live)")
        order = cs.sweep_order(live, self.geometry_order)
        candidates = [reference] if reference else order
        ref = next((c for c in candidates if self.tiles[c].settings is not None
                    and all(self.tiles[c].settings.current.get(f, 0) > 0 for f in SETTINGS_FIELDS)), None)
        if ref is None:
            which = reference or "any live camera"
            return ConsoleNotice("error", f"no exposure values from {which}: it cannot report its exposure and white "
                                          "balance (lock from a camera that can)")
        values = {f: float(self.tiles[ref].settings.current[f]) for f in SETTINGS_FIELDS}
        await self._publish(node.keys.camera_settings, CameraSettings(node.id, rid, "lock", [], **values))
        asyncio.get_running_loop().create_task(self._lock_answers(rid, live))
        return ConsoleNotice("info", f"lock sent to every camera: exposure {values['exposure_us']:.0f} us, ISO "
                                     f"{values['iso']:.0f}, white balance {values['wb_kelvin']:.0f} K (from {ref})")

    async def _lock_answers(self, rid: str, cams: list[str]) -> None:
        await asyncio.sleep(LOCK_ANSWER_S)
        silent = [c for c in cams if c in self.tiles and self.tiles[c].alive and
                  (self.tiles[c].settings is None or self.tiles[c].settings.request_id != rid)]
        if silent:
            self.broadcast(ConsoleNotice("warning", f"no answer to the lock from {', '.join(silent)}"))

    async def shoot(self, countdown_s: float) -> ConsoleNotice:
        node, p = self.node, self.progress
        if node is None:
            return ConsoleNotice("error", "the console is not connected to the rig")
        if p.running(time.monotonic()):
            where = p.message or p.state
            return ConsoleNotice("error", f"a shot is already running ({p.shot or 'requested'}: {where}); wait for its "
                                          "video, then shoot again")
        rid = f"console-{secrets.token_hex(4)}"
        self.progress = cs.ShotProgress(request_id=rid, state="requested", started_mono=time.monotonic(),
                                        message=f"shot requested after a {countdown_s:g} s countdown")
        await self._publish(node.keys.shoot_request, ShootRequest(node.id, rid, {}))
        return ConsoleNotice("info", "shot requested")

    async def render(self, shot: str, **options) -> ConsoleNotice:
        node = self.node
        if node is None:
            return ConsoleNotice("error", "the console is not connected to the rig")
        rid = f"r{time.strftime('%H%M%S')}-{secrets.token_hex(2)}"
        try:
            msg = RenderRequest(node.id, rid, shot, **options)
            encode(msg)
            decode(encode(msg), RenderRequest)  # the message's own checks
        except ProtocolError as exc:
            return ConsoleNotice("error", f"re-render refused: {exc}")
        await self._publish(node.keys.render_request, msg)
        return ConsoleNotice("info", f"re-render {rid} of shot {shot} asked")

    # -- the store ------------------------------------------------------------------------------
    async def listing(self, limit: int = 20) -> StoreListing | None:
        node = self.node
        if node is None:
            return None

        def ask() -> StoreListing | None:
            for reply in node.session.get(node.keys.store_list, payload=encode(StoreListRequest(node.id, limit)),
                                          timeout=5.0):
                if reply.ok is not None:
                    try:
                        return decode(reply.ok.payload.to_bytes(), StoreListing)
                    except ProtocolError as exc:
                        log.warning("bad store listing: %s", exc)
            return None

        return await asyncio.get_running_loop().run_in_executor(None, ask)

    async def fetch(self, shot: str, relpath: str, timeout_s: float = 20.0) -> bytes | None:
        node = self.node
        if node is None:
            return None
        return await asyncio.to_thread(node.fetch_store, shot, relpath, timeout_s)
