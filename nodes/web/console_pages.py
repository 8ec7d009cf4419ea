"""The console's page side: its WebSocket (``/console/ws``) and its HTTPS files.

A console page says ``console_hello``; the gateway answers ``console_welcome`` (is a password
needed, is this connection in). With security on, nothing else is accepted before a
``console_login`` with the operator's password opened the operator's session. An authed page gets
``console_state`` every second and sends ``console_lock`` / ``console_shoot`` / ``console_render``
/ ``console_gallery``; every refusal comes back as a ``console_notice`` the page shows.

HTTPS (each with the token of the welcome, ``?t=``): ``/console/thumb/<cam>.jpg`` (the latest
thumbnail), ``/console/files/<shot>/<relpath>`` (a stored file, through the host's store; add
``&download=1`` for an attachment) and ``/console/zip/<shot>.zip`` (the shot folder).
"""

from __future__ import annotations

import asyncio
import io
import logging
import re
import zipfile
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from nodes.web.console import Console
from nodes.web.https import _response, file_response, http_response, not_found
from pipeline.shotdir import REPORT_JSON, SHOT_JSON, StoreError, safe_relpath
from protocol.errors import ProtocolError
from protocol.messages import (
    CONSOLE_PAGE_MESSAGES,
    CONSOLE_PROTOCOL_VERSION,
    ConsoleGallery,
    ConsoleGalleryList,
    ConsoleHello,
    ConsoleLock,
    ConsoleLogin,
    ConsoleNotice,
    ConsoleRender,
    ConsoleShoot,
    ConsoleState,
    ConsoleWelcome,
    decode_json,
    encode_json,
)

STATE_PERIOD_S = 1.0
HELLO_TIMEOUT_S = 10.0
CTYPES = {".mp4": "video/mp4", ".gif": "image/gif", ".webp": "image/webp", ".jpg": "image/jpeg",
          ".png": "image/png", ".json": "application/json", ".ply": "application/octet-stream"}
MUTABLE = (SHOT_JSON, REPORT_JSON)           # never cached: the host rewrites them
THUMB_RE = re.compile(r"/console/thumb/([A-Za-z0-9_-]{1,64})\.jpg")
FILE_RE = re.compile(r"/console/files/([A-Za-z0-9_-]{1,64})/(.+)")
ZIP_RE = re.compile(r"/console/zip/([A-Za-z0-9_-]{1,64})\.zip")

log = logging.getLogger("web.console")


class ConsolePages:
    """The console's WebSocket handler and HTTPS answers (``console`` its ``Console``)."""

    def __init__(self, console: Console):
        self.console = console
        self.gw = console.gw

    def send(self, ws, msg) -> None:
        self.gw.send(ws, msg)

    async def handler(self, ws: ServerConnection) -> None:
        con = self.console
        try:
            hello = decode_json(await asyncio.wait_for(ws.recv(), HELLO_TIMEOUT_S), ConsoleHello)
        except (TimeoutError, ConnectionClosed, ProtocolError) as exc:
            log.warning("console connection without a valid hello: %s", exc)
            await ws.close(4002, "expected console_hello")
            return
        if hello.page_version != CONSOLE_PROTOCOL_VERSION:
            await ws.send(encode_json(ConsoleWelcome(self.gw.config.rig, con.auth_needed, False, "",
                                                     f"this console page is of another version ({hello.page_version}, "
                                                     f"the gateway speaks {CONSOLE_PROTOCOL_VERSION}): reload it")))
            await ws.close(4001, "console version")
            return
        authed = False
        if not con.auth_needed or (hello.token and con.check_token(hello.token) and con.node is not None):
            authed, text = await con.login(None) if not con.auth_needed else (True, "")
        else:
            text = "the rig runs with security: enter the operator's password"
        token = hello.token if authed and hello.token and con.check_token(hello.token) else (
            con.new_token() if authed else "")
        await ws.send(encode_json(ConsoleWelcome(self.gw.config.rig, con.auth_needed, authed, token, text)))
        pusher = None
        try:
            if authed:
                pusher = self._enter(ws)
            async for raw in ws:
                try:
                    msg = decode_json(raw, CONSOLE_PAGE_MESSAGES) if isinstance(raw, str) else None
                except ProtocolError as exc:
                    self.send(ws, ConsoleNotice("error", f"the gateway could not read that request: {exc}"))
                    continue
                if isinstance(msg, ConsoleLogin) and not authed:
                    authed, text = await con.login(msg.password)
                    token = con.new_token() if authed else ""
                    self.send(ws, ConsoleWelcome(self.gw.config.rig, con.auth_needed, authed, token,
                                                 text or "operator logged in"))
                    if authed:
                        log.info("console: operator logged in")
                        pusher = self._enter(ws)
                elif not authed:
                    self.send(ws, ConsoleNotice("error", "log in first: the console needs the operator's password"))
                elif msg is not None:
                    await self._dispatch(ws, msg, token)
        except ConnectionClosed:
            pass
        finally:
            if pusher is not None:
                pusher.cancel()
            con.pages.discard(ws)

    def _enter(self, ws) -> asyncio.Task:
        self.console.pages.add(ws)
        return asyncio.get_running_loop().create_task(self._push_state(ws))

    async def _push_state(self, ws) -> None:
        con = self.console
        while True:
            up = con.rig_up()
            text = (f"rig {self.gw.config.rig}: {sum(t.alive for t in con.tiles.values())} cameras live" if up
                    else self.gw.rig_msg().message)
            self.send(ws, ConsoleState(up, text, con.camera_tiles(), con.progress.to_dict()))
            await asyncio.sleep(STATE_PERIOD_S)

    async def _dispatch(self, ws, msg, token: str) -> None:
        con = self.console
        if isinstance(msg, ConsoleLock):
            self.send(ws, await con.lock(msg.mode, msg.reference))
        elif isinstance(msg, ConsoleShoot):
            self.send(ws, await con.shoot(msg.countdown_s))
        elif isinstance(msg, ConsoleRender):
            options = {k: getattr(msg, k) for k in ("duration_s", "speed", "easing", "gif", "webp", "boomerang", "at_s")}
            self.send(ws, await con.render(msg.shot, **options))
        elif isinstance(msg, ConsoleGallery):
            listing = await con.listing(msg.limit)
            if listing is None:
                self.send(ws, ConsoleNotice("error", "the host did not answer the store listing"))
            else:
                self.send(ws, ConsoleGalleryList(listing.shots))

    # -- HTTPS ----------------------------------------------------------------------------------
    async def process_request(self, connection, request):
        """websockets' ``process_request``: the console's files here, everything else as before."""
        url = urlsplit(request.path)
        if not url.path.startswith("/console/") or url.path == "/console/ws":
            return http_response(connection, request, self.gw.static_dir, self.gw.results_dir)
        query = parse_qs(url.query)
        if not self.console.check_token((query.get("t") or [""])[0]):
            return _response(connection, "text/plain; charset=utf-8", b"log in to the console first\n", 403)
        m = THUMB_RE.fullmatch(url.path)
        if m:
            tile = self.console.tiles.get(m.group(1))
            if tile is None or not tile.preview:
                return not_found(connection, "no thumbnail yet")
            return _response(connection, "image/jpeg", tile.preview)
        m = FILE_RE.fullmatch(url.path)
        if m:
            return await self._file(connection, request, m.group(1), m.group(2), "download" in query)
        m = ZIP_RE.fullmatch(url.path)
        if m:
            return await self._zip(connection, m.group(1))
        return not_found(connection)

    async def _stored(self, shot: str, relpath: str) -> bytes | None:
        """A stored file of the shot, cached under DATA/web/console/ (except the files the host rewrites)."""
        cache = self.gw.data_dir / "web" / "console" / shot / relpath
        if relpath not in MUTABLE and cache.is_file():
            return await asyncio.to_thread(cache.read_bytes)
        data = await self.console.fetch(shot, relpath)
        if data and relpath not in MUTABLE:
            from viewsynth.camera import write_atomic

            await asyncio.to_thread(write_atomic, cache, data)
        return data

    async def _file(self, connection, request, shot: str, relpath: str, download: bool):
        try:
            relpath = safe_relpath(relpath)
        except StoreError as exc:
            return not_found(connection, str(exc))
        data = await self._stored(shot, relpath)
        if not data:
            return not_found(connection, f"shot {shot} has no {relpath} in the host's store")
        name = f"{shot}-{relpath.replace('/', '-')}"
        extra = {"Content-Disposition": f'attachment; filename="{name}"'} if download else None
        suffix = "." + relpath.rsplit(".", 1)[-1] if "." in relpath else ""
        return file_response(connection, request, data, CTYPES.get(suffix, "application/octet-stream"), extra)

    async def _zip(self, connection, shot: str):
        listing = await self.console.listing(100)
        entry = next((e for e in (listing.shots if listing else []) if e.get("shot") == shot), None)
        if entry is None:
            return not_found(connection, f"shot {shot} is not in the host's store")
        buf = io.BytesIO()
        missing = []
        with zipfile.ZipFile(buf, "w") as z:
            for rel in entry.get("files", []):
                data = await self._stored(shot, rel)
                if data is None:
                    missing.append(rel)
                    continue
                packed = zipfile.ZIP_STORED if rel.endswith((".mp4", ".jpg", ".png", ".gif", ".webp")) \
                    else zipfile.ZIP_DEFLATED
                z.writestr(f"{shot}/{rel}", data, compress_type=packed)
            if missing:
                z.writestr(f"{shot}/MISSING.txt", "not fetched from the store:\n" + "\n".join(missing) + "\n")
        return _response(connection, "application/zip", buf.getvalue(), 200,
                         {"Content-Disposition": f'attachment; filename="{shot}.zip"'})
