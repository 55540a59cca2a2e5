"""The console's web server: one page, one event stream, a few POST actions, all behind a token.

Security, as Jupyter does it:

- it binds 127.0.0.1 unless told otherwise (``rig console --host`` warns for another address);
- a random token is made per start (:func:`make_token`), written to ``RUN_DIR/console.token``
  (mode 0600, removed when the console stops) and printed in the URL; every request needs it
  (``?token=``, or the header ``X-Rig-Token``), the page, the event stream and every action
  alike: 401 without it;
- actions are POSTs with a JSON body only; a POST whose ``Origin`` is not the console's own
  (a page of another site, which could otherwise make the browser send it) is refused with 403.

Routes: ``GET /`` the page (HTML, script and style in one document: nothing else is fetched);
``GET /events`` the server-sent events (``init`` once, ``batch`` at :data:`BATCH_HZ`,
``status`` every :data:`STATUS_S`); ``GET /api/status`` the last status; ``POST /api/fault/inject``,
``/api/fault/clear``, ``/api/cmd``, ``/api/record/start``, ``/api/record/stop``;
``GET /recordings/NAME`` a recording of the console, as a download.

The server is one asyncio loop, which also reads the buses (:meth:`rig.console.feed.Feed.attach`);
every action runs in one worker thread, in turn, so that two actions never meet, and the status
reads in another, so that a button never waits behind one.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import os
import secrets
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from aiohttp import web

from rig.console import page
from rig.errors import RigError, UsageError

log = logging.getLogger("rig.console")

#: Batches of samples per second pushed to each page.
BATCH_HZ = 25.0
#: Seconds between two status events (nodes, faults, recordings).
STATUS_S = 1.0
#: The token file in the run directory.
TOKEN_FILE = "console.token"
#: Events queued for a page that reads slowly; past that the oldest are dropped.
QUEUE_MAX = 100


def make_token() -> str:
    return secrets.token_urlsafe(32)


def write_token(run_dir: Path, token: str) -> Path:
    """``RUN_DIR/console.token``, mode 0600 (replacing one left by a console that was killed)."""
    path = Path(run_dir) / TOKEN_FILE
    tmp = path.with_name(f".{TOKEN_FILE}.{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, (token + "\n").encode())
    finally:
        os.close(fd)
    os.replace(tmp, path)
    return path


def sse(kind: str, data: Any) -> bytes:
    return f"event: {kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


class Console:
    """The server of one rig's console.

    Parameters
    ----------
    state : rig.console.state.ConsoleState
        What the page shows (feed, status, actions).
    token : str
        The token every request must carry.
    """

    def __init__(self, state: Any, token: str):
        self.state = state
        self.token = token
        self.clients: set[asyncio.Queue] = set()
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="console-action")
        # the status reads (files, the brokers' fault tables) in their own thread: a button
        # never waits behind one on a busy machine
        self.status_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="console-status")
        self.last_status: dict[str, Any] = {}
        self.events_sent = 0
        self._tasks: list[asyncio.Task] = []

    # ------------------------------------------------------------------ the app
    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard], client_max_size=64 * 1024)
        app.router.add_get("/", self._page)
        app.router.add_get("/events", self._events)
        app.router.add_get("/api/status", self._status)
        app.router.add_post("/api/fault/inject", self._action("inject"))
        app.router.add_post("/api/fault/clear", self._action("clear"))
        app.router.add_post("/api/cmd", self._action("command"))
        app.router.add_post("/api/record/start", self._action("record_start"))
        app.router.add_post("/api/record/stop", self._action("record_stop"))
        app.router.add_get("/recordings/{name}", self._recording)
        app.on_startup.append(self._start_loops)
        app.on_shutdown.append(self._stop_loops)
        return app

    def _token_of(self, request: web.Request) -> str:
        got = request.query.get("token") or request.headers.get("X-Rig-Token") or ""
        auth = request.headers.get("Authorization", "")
        if not got and auth.lower().startswith("token "):
            got = auth[6:].strip()
        return got

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        if not hmac.compare_digest(self._token_of(request).encode(), self.token.encode()):
            return web.Response(status=401, text="401: this console needs its token: open the URL that "
                                "`rig console` printed (http://HOST:PORT/?token=...)\n")
        if request.method not in ("GET", "HEAD"):
            origin = request.headers.get("Origin")
            if origin is not None and origin != f"{request.scheme}://{request.host}":
                return web.json_response({"ok": False, "error": f"error: refused: a request from {origin}, "
                                          "not from this console's page"}, status=403)
            if request.content_type != "application/json":
                return web.json_response({"ok": False, "error": "error: expected a JSON body"}, status=415)
        return await handler(request)

    # ------------------------------------------------------------------ pages and data
    async def _page(self, request: web.Request) -> web.Response:
        return web.Response(text=page.html(), content_type="text/html", charset="utf-8",
                            headers={"Cache-Control": "no-store", "Referrer-Policy": "no-referrer",
                                     "Content-Security-Policy": page.CSP, "X-Frame-Options": "DENY"})

    async def _status(self, request: web.Request) -> web.Response:
        return web.json_response(self.last_status)

    async def _events(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-store",
                                           "X-Accel-Buffering": "no"})
        await resp.prepare(request)
        q: asyncio.Queue = asyncio.Queue(maxsize=QUEUE_MAX)
        loop = asyncio.get_running_loop()
        init = await loop.run_in_executor(None, self.state.init)
        await resp.write(sse("init", init))
        if self.last_status:
            await resp.write(sse("status", self.last_status))
        self.clients.add(q)
        try:
            while True:
                data = await q.get()
                if data is None:
                    break
                await resp.write(data)
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self.clients.discard(q)
        return resp

    def _action(self, name: str):
        async def handler(request: web.Request) -> web.Response:
            try:
                body = await request.json()
            except (ValueError, UnicodeDecodeError):
                return web.json_response({"ok": False, "error": "error: expected a JSON object"}, status=400)
            if not isinstance(body, dict):
                return web.json_response({"ok": False, "error": "error: expected a JSON object"}, status=400)
            loop = asyncio.get_running_loop()
            try:
                out = await loop.run_in_executor(self.pool, self.state.act, name, body)
            except UsageError as exc:
                return web.json_response({"ok": False, "error": f"error: {exc}"}, status=400)
            except RigError as exc:
                return web.json_response({"ok": False, "error": f"error: {exc}"}, status=409)
            self._kick_status()
            return web.json_response(out)
        return handler

    async def _recording(self, request: web.Request) -> web.StreamResponse:
        path = self.state.recording_file(request.match_info["name"])
        if path is None:
            return web.Response(status=404, text="404: no such recording of this console\n")
        return web.FileResponse(path, headers={"Content-Disposition": f'attachment; filename="{path.name}"'})

    # ------------------------------------------------------------------ the loops
    async def _start_loops(self, app: web.Application) -> None:
        self.state.feed.attach(asyncio.get_running_loop())
        self._wake = asyncio.Event()
        self._tasks = [asyncio.create_task(self._batches()), asyncio.create_task(self._statuses())]

    async def _stop_loops(self, app: web.Application) -> None:
        self.state.feed.detach()
        for t in self._tasks:
            t.cancel()
        for q in list(self.clients):
            _offer(q, None)
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self.pool.shutdown(wait=True, cancel_futures=True)
        self.status_pool.shutdown(wait=True, cancel_futures=True)

    def _broadcast(self, data: bytes) -> None:
        for q in list(self.clients):
            _offer(q, data)
        self.events_sent += 1

    async def _batches(self) -> None:
        """Every 1/BATCH_HZ s, on absolute deadlines: what the feed gathered, to every page."""
        period = 1.0 / BATCH_HZ
        due = time.monotonic()
        while True:
            due += period
            delay = due - time.monotonic()
            if delay < -period:  # fell behind (a stalled machine): start again from now
                due = time.monotonic()
            await asyncio.sleep(max(0.0, delay))
            self.state.feed.check_readers()
            if not self.clients:
                self.state.feed.take(set())  # keep nothing pending for pages that are not there
                continue
            self._broadcast(sse("batch", self.state.feed.take()))

    def _kick_status(self) -> None:
        wake = getattr(self, "_wake", None)
        if wake is not None:
            wake.set()

    async def _statuses(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                self.last_status = await loop.run_in_executor(self.status_pool, self.state.status)
            except RuntimeError:  # the pool is shut down: the server stops
                return
            self._broadcast(sse("status", self.last_status))
            self._wake.clear()
            try:
                await asyncio.wait_for(self._wake.wait(), STATUS_S)
            except TimeoutError:
                pass


def _offer(q: asyncio.Queue, data: bytes | None) -> None:
    """Queue ``data`` for one page; a page that does not read loses its oldest events."""
    while True:
        try:
            q.put_nowait(data)
            return
        except asyncio.QueueFull:
            try:
                q.get_nowait()
            except asyncio.QueueEmpty:
                pass


async def serve(console: Console, host: str, port: int, on_ready) -> None:
    """Run ``console`` on ``host:port`` until cancelled; ``on_ready(port)`` once it listens."""
    runner = web.AppRunner(console.app(), handle_signals=False, access_log=None)
    await runner.setup()
    try:
        site = web.TCPSite(runner, host, port, reuse_address=True)
        await site.start()
        on_ready(int(runner.addresses[0][1]) if runner.addresses else port)
        await asyncio.Event().wait()
    finally:
        await runner.cleanup()


__all__ = ["BATCH_HZ", "Console", "STATUS_S", "TOKEN_FILE", "make_token", "serve", "sse", "write_token"]
