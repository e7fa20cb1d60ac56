"""The page's HTTP API and its live event streams (Starlette on uvicorn).

Routes (JSON unless said otherwise; a browser is its ``fairway_rider`` cookie, HttpOnly, SameSite=Lax):

    GET  /                       the page (static/index.html); ``?kiosk=PLACE`` for a kiosk at PLACE
    GET  /static/...             app.js, style.css
    GET  /course.png             the course map with place names (rendered once)
    GET  /api/course             course size (metres), places, how the map image maps onto course metres
    GET  /api/rides              this browser's rides and the site's state
    POST /api/rides              ask for a ride: {pickup, dropoff, passengers?, request_id?, rider?}
                                 (``rider``: a name, up to 64 characters, for the operator's view; the page's
                                 own form sends none)
    POST /api/rides/{id}/cancel  cancel one of this browser's rides (the server shows the ride's secret)
    POST /api/rides/{id}/dismiss stop showing an ended ride
    POST /api/locate             {lat, lon, accuracy_m?}: a phone's position on the course
    POST /api/session/reset      a kiosk starts over: a new, empty session
    POST /api/session/link       a one-time link (10 min) that lets another browser join this session
    GET  /join/{token}           use such a link
    GET  /api/events             server-sent events: snapshot, ride, pose, site
    GET  /healthz                the server's own state

A refusal is ``{"error": {"code", "title", "message", "suggestions", "field"}}``: the dispatcher's codes of
protocol §6 with its own message, or ``bad_request``, ``too_many_rides``, ``not_your_ride``, ``site_unreachable``
from this server. POSTs from another origin are refused (403).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from urllib.parse import urlsplit

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, RedirectResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

import schemas
from schemas import Location, RideEvent

from ..ride_cli import Refused, Unavailable
from . import words
from .course_map import CourseMap
from .errors import BadInput
from .rides import Book, Ride, Session

log = logging.getLogger(__name__)

COOKIE = "fairway_rider"
RIDER_MAX = 64  # characters of a rider's name (RideRequest.rider)
COOKIE_MAX_AGE = 2 * 86400
MAX_BODY = 8192
KEEPALIVE_S = 15.0
MAX_PENDING_STATES = 8
STATIC = Path(str(resources.files(__package__) / "static"))
SECURITY_HEADERS = {
    "content-security-policy": "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
                               "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'self'",
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",  # join links carry a token in their path
}


@dataclass
class WebConfig:
    """Settings of one fleet-web server. Times in wall seconds unless said otherwise."""

    site: str = "demo"
    pose_hz: float = 4.0  # cart positions sent to each page per second, at most
    status_every_s: float = 15.0  # each open ride's status (and ETA) asked again this often
    fleet_every_s: float = 10.0  # queue positions of waiting rides refreshed this often
    max_status_in_flight: int = 8
    state_path: Path | None = None  # sessions and their rides' secrets survive a restart here


class Stream:
    """One open event stream (a browser tab): what is waiting to be sent to it. Positions and views of a ride in
    the same state keep only the newest; each new state of a ride is sent (a rider may see every step even when
    the dispatcher emits several at once), at most :data:`MAX_PENDING_STATES` per ride."""

    def __init__(self, session: Session):
        self.session = session
        self.rides: dict[str, list[dict]] = {}
        self.poses: dict[str, dict] = {}
        self.site: dict | None = None
        self.wake = asyncio.Event()

    def push(self, kind: str, key: str, data: dict) -> None:
        if kind == "ride":
            pending = self.rides.setdefault(key, [])
            if pending and pending[-1]["state"] == data["state"]:
                pending[-1] = data
            else:
                pending.append(data)
                del pending[:-MAX_PENDING_STATES]
            self.poses.pop(key, None)  # the view carries the pose
        elif kind == "pose":
            self.poses[key] = data
        else:
            self.site = data
        self.wake.set()

    def drain(self) -> list[tuple[str, dict]]:
        out = [("site", self.site)] if self.site is not None else []
        out += [("ride", v) for views in self.rides.values() for v in views]
        out += [("pose", v) for v in self.poses.values()]
        self.site = None
        self.rides = {}
        self.poses = {}
        self.wake.clear()
        return out


class Hub:
    """Every open stream, by the session it belongs to."""

    def __init__(self):
        self.streams: dict[Session, set[Stream]] = {}
        self.closing = asyncio.Event()
        self.sent = 0

    def add(self, stream: Stream) -> None:
        self.streams.setdefault(stream.session, set()).add(stream)

    def remove(self, stream: Stream) -> None:
        group = self.streams.get(stream.session)
        if group is not None:
            group.discard(stream)
            if not group:
                del self.streams[stream.session]

    def to_session(self, session: Session, kind: str, key: str, data: dict) -> None:
        for stream in self.streams.get(session, ()):
            stream.push(kind, key, data)

    def to_all(self, kind: str, data: dict) -> None:
        for group in self.streams.values():
            for stream in group:
                stream.push(kind, kind, data)

    def count(self) -> int:
        return sum(len(g) for g in self.streams.values())

    def close(self) -> None:
        """End every stream now (the server is stopping: open streams would hold it up)."""
        self.closing.set()
        for group in self.streams.values():
            for stream in group:
                stream.wake.set()


class Web:
    """The server's state: the book of sessions and rides, the site link, the open streams."""

    def __init__(self, cfg: WebConfig, course_map: CourseMap, book: Book, site_factory):
        self.cfg = cfg
        self.map = course_map
        self.book = book
        self.site_factory = site_factory  # (loop, on_event, on_presence) -> SiteLink (or a test double)
        self.site = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.hub: Hub | None = None
        self.up = False
        self.up_since = time.time()
        self.status_at: dict[str, float] = {}
        self.last_fleet = 0.0
        self.last_save = 0.0
        self.phases: dict[str, str] = {}
        self.tasks: set[asyncio.Task] = set()
        self.in_flight: set[str] = set()
        self.counters = {"rides_requested": 0, "rides_refused": 0, "cancels": 0, "status_queries": 0,
                         "stream_messages": 0}

    # --- site state -------------------------------------------------------------------------------------------
    def site_json(self) -> dict:
        if self.site is None or not self.site.ready:
            state = "connecting"
            message = "Connecting to the cart system. This page keeps trying and updates by itself."
        elif self.up:
            state, message = "up", "Connected to the cart system."
        else:
            state = "down"
            message = ("The cart system cannot be reached right now. Rides already asked for go on; this page "
                       "keeps trying and updates by itself.")
        if self.site is not None and getattr(self.site, "error", None):
            message = "This server cannot connect to the cart system (its settings are wrong); tell the pro shop."
        return {"state": state, "up": state == "up", "message": message, "since": self.up_since}

    def on_presence(self, up: bool) -> None:
        if up == self.up:
            return
        self.up = up
        self.up_since = time.time()
        log.info("the dispatcher is %s", "present" if up else "gone")
        if up:  # events published while we were cut off are lost for us (protocol §7.2): ask for every ride
            for ride in self.book.open_rides():
                ride.needs_status = True
        self.hub.to_all("site", self.site_json())

    def on_event(self, ev: RideEvent) -> None:
        ride = self.book.on_event(ev)
        if ride is not None:
            self.publish(ride)

    def publish(self, ride: Ride) -> None:
        view = self.book.view(ride)
        self.phases[ride.ride_id] = view["phase"]
        self.hub.to_session(ride.owner, "ride", ride.ride_id, view)

    # --- background work --------------------------------------------------------------------------------------
    async def start(self) -> None:
        loop = self.loop = asyncio.get_running_loop()
        self.hub = Hub()
        if self.cfg.state_path is not None and self.cfg.state_path.exists():
            try:
                n = self.book.load(self.cfg.state_path)
                log.info("loaded %d rides from %s", n, self.cfg.state_path)
            except (OSError, ValueError, KeyError, TypeError, schemas.SchemaError) as exc:
                log.error("cannot read the saved sessions in %s (%s); starting without them", self.cfg.state_path,
                          exc)
        self.site = self.site_factory(loop, self.on_event, self.on_presence)
        self.site.start()
        self._spawn(self._pose_loop())
        self._spawn(self._upkeep_loop())

    async def stop(self) -> None:
        self.hub.close()
        for task in list(self.tasks):
            task.cancel()
        for task in list(self.tasks):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self.save(force=True)
        if self.site is not None:
            await asyncio.to_thread(self.site.close)

    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.get_running_loop().create_task(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)
        return task

    async def _pose_loop(self) -> None:
        period = 1.0 / self.cfg.pose_hz
        while True:
            await asyncio.sleep(period)
            try:
                self.flush_poses()
            except Exception:
                log.exception("sending cart positions failed")

    def flush_poses(self) -> None:
        """Send every page the newest position of its rides' carts (and a new phase when one changed)."""
        for cart, pose in self.site.take_poses().items():
            self.book.set_pose(cart, pose)
            data = pose.to_json(cart)
            for ride in self.book.rides_of_cart(cart):
                if self.book.phase(ride) != self.phases.get(ride.ride_id):
                    self.publish(ride)
                else:
                    self.hub.to_session(ride.owner, "pose", ride.ride_id, {**data, "ride_id": ride.ride_id})

    async def _upkeep_loop(self) -> None:
        last_expire = time.monotonic()
        while True:
            await asyncio.sleep(0.5)
            try:
                self.upkeep()
                if time.monotonic() - last_expire > 60:
                    last_expire = time.monotonic()
                    self.book.expire()
                self.save()
            except Exception:
                log.exception("upkeep failed")

    def upkeep(self) -> None:
        """Follow the right carts' poses; ask for the status of rides that need it; refresh queue positions."""
        self.site.want_carts(self.book.carts_wanted())
        if not (self.site.ready and self.up):
            return
        now = time.monotonic()
        due = [r for r in self.book.rides.values() if r.ride_id not in self.in_flight and
               (r.needs_status or (not r.ended and now - self.status_at.get(r.ride_id, 0.0) > self.cfg.status_every_s))]
        due.sort(key=lambda r: (not r.needs_status, self.status_at.get(r.ride_id, 0.0)))
        for ride in due[: max(0, self.cfg.max_status_in_flight - len(self.in_flight))]:
            self.in_flight.add(ride.ride_id)
            self.status_at[ride.ride_id] = now
            self._spawn(self._refresh(ride.ride_id))
        waiting = any(r.state in ("requested", "queued") for r in self.book.rides.values())
        if waiting and now - self.last_fleet > self.cfg.fleet_every_s and "fleet" not in self.in_flight:
            self.last_fleet = now
            self.in_flight.add("fleet")
            self._spawn(self._queue_positions())
        for rid in [r for r in self.status_at if r not in self.book.rides]:
            del self.status_at[rid]

    async def _refresh(self, ride_id: str) -> None:
        try:
            self.counters["status_queries"] += 1
            client = self.site.client
            ride = self.book.rides.get(ride_id)
            if ride is not None:  # the client shows a ride's secret with its queries (a status may need it)
                client.secrets.setdefault(ride_id, ride.secret)
            st = await asyncio.to_thread(client.status, ride_id)
            ride = self.book.on_status(st)
        except Refused as exc:
            ride = None
            if exc.msg.code == "unknown_ride":
                ride = self.book.forget_ride(ride_id, "The cart system no longer knows this ride.")
        except (Unavailable, AttributeError):  # no dispatcher (or the session closed meanwhile): later
            ride = None
        finally:
            self.in_flight.discard(ride_id)
        if ride is not None:
            self.publish(ride)

    async def _queue_positions(self) -> None:
        try:
            fs = await asyncio.to_thread(self.site.client.fleet)
            waiting = [r.ride_id for r in fs.rides if r.state in ("requested", "queued")]
            for ride in self.book.set_queue_positions(waiting):
                self.publish(ride)
        except (Refused, Unavailable, AttributeError):
            pass
        finally:
            self.in_flight.discard("fleet")

    def save(self, force: bool = False) -> None:
        if self.cfg.state_path is None or not self.book.dirty:
            return
        if not force and time.monotonic() - self.last_save < 2.0:
            return
        self.last_save = time.monotonic()
        try:
            self.book.save(self.cfg.state_path)
        except OSError as exc:
            log.error("cannot save the sessions to %s: %s", self.cfg.state_path, exc)

    # --- asking and cancelling --------------------------------------------------------------------------------
    def parse_location(self, value, what: str) -> Location:
        """A Location from the page: a place name (``tee-7``, or as shown, ``Tee 7``), ``{x, y}`` course metres
        or ``{lat, lon}`` WGS84 degrees."""
        if isinstance(value, dict) and set(value) == {"place"}:
            value = value["place"]
        if isinstance(value, str):
            value = value.strip()
            if not value:
                raise BadInput(f"choose a {what}", what)
            value = self.map_place(value)
        try:
            return schemas.messages.check_location(value, what)
        except schemas.SchemaError as exc:
            raise BadInput(f"the {what} is not a place, a map point or a position: {exc}", what) from None

    def map_place(self, text: str) -> str:
        """A place as typed (any case, spaces or dashes, its label) -> its name; anything else as typed."""
        key = "-".join(text.lower().replace("_", " ").replace("-", " ").split())
        for name in self.map.course.places:
            if name.lower() == key:
                return name
        return text

    @staticmethod
    def parse_rider(value) -> str | None:
        """The rider's name as given (``RideRequest.rider``: at most 64 characters), None for none."""
        if value is None:
            return None
        if not isinstance(value, str):
            raise BadInput("the rider's name must be text", "rider")
        name = " ".join(value.split())
        if len(name) > RIDER_MAX or not name.isprintable():
            raise BadInput(f"the rider's name must be at most {RIDER_MAX} printable characters", "rider")
        return name or None

    async def request_ride(self, session: Session, body: dict) -> Ride:
        if not isinstance(body, dict):
            raise BadInput("send a JSON object with pickup and dropoff")
        pickup = self.parse_location(body.get("pickup"), "pickup")
        dropoff = self.parse_location(body.get("dropoff"), "dropoff")
        passengers = body.get("passengers", 1)
        if type(passengers) is not int or not 1 <= passengers <= 8:
            raise BadInput("passengers must be a whole number from 1 to 8", "passengers")
        rider = self.parse_rider(body.get("rider"))
        request_id = self.book.dispatcher_request_id(session, body.get("request_id"))
        again = next((r for r in session.rides.values() if r.request_id == request_id), None)
        if again is None:
            self.book.check_room(session)
        secret = self.book.secret_for(session, request_id)
        client = self._client()
        self.counters["rides_requested"] += 1
        acc = await asyncio.to_thread(client.request, pickup, dropoff, passengers, request_id, rider, secret)
        ride = self.book.add_ride(session, acc, pickup, dropoff, passengers, secret)
        self.status_at[ride.ride_id] = time.monotonic()
        self.publish(ride)
        return ride

    async def cancel_ride(self, session: Session, ride_id: str) -> Ride:
        ride = session.rides.get(ride_id)
        if ride is None:
            raise KeyError(ride_id)
        client = self._client()
        st = await asyncio.to_thread(client.cancel, ride_id, "cancelled by the rider (web)", ride.secret)
        self.counters["cancels"] += 1
        self.book.on_status(st)
        self.publish(ride)
        return ride

    def _client(self):
        client = self.site.client if self.site is not None else None
        if client is None:
            raise Unavailable("the cart system cannot be reached yet")
        return client


# --- HTTP ---------------------------------------------------------------------------------------------------
def error(status: int, code: str, message: str, title: str | None = None, suggestions=(), field=None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "title": title or message, "message": message,
                                   "suggestions": list(suggestions), "field": field}}, status_code=status,
                        headers=SECURITY_HEADERS)


def refusal(web: Web, exc: Refused, body: dict | None = None) -> JSONResponse:
    msg = exc.msg
    field = None
    if msg.code == "invalid_location" and isinstance(body, dict):
        for what in ("pickup", "dropoff"):
            value = body.get(what)
            value = value.get("place") if isinstance(value, dict) else value
            if isinstance(value, str) and web.map_place(value.strip()) not in web.map.course.places:
                field = what
                break
    labels = [web.map.by_name[s].label if s in web.map.by_name else s for s in msg.suggestions]
    return JSONResponse({"error": {"code": msg.code, "title": words.refusal_title(msg.code),
                                   "message": words.dispatcher_message(msg.message),
                                   "suggestions": [{"name": n, "label": lb} for n, lb in zip(msg.suggestions, labels,
                                                                                             strict=True)],
                                   "field": field}}, status_code=422, headers=SECURITY_HEADERS)


def unreachable(exc: Exception) -> JSONResponse:
    return error(503, "site_unreachable", f"The cart system did not answer ({exc}). Please try again in a moment.",
                 title="The cart system cannot be reached right now.")


def build_app(web: Web) -> Starlette:
    """The Starlette application of one :class:`Web`."""

    def session_of(request: Request) -> tuple[Session, str | None]:
        """The browser's session, and a new cookie to set when it had none (or an unknown one)."""
        session = web.book.session(request.cookies.get(COOKIE))
        if session is not None:
            return session, None
        cookie, session = web.book.new_session()
        return session, cookie

    def finish(response: Response, request: Request, cookie: str | None) -> Response:
        if cookie is not None:
            response.set_cookie(COOKIE, cookie, max_age=COOKIE_MAX_AGE, httponly=True, samesite="lax",
                                secure=request.url.scheme == "https")
        for k, v in SECURITY_HEADERS.items():
            response.headers.setdefault(k, v)
        return response

    def same_origin(request: Request) -> bool:
        origin = request.headers.get("origin")
        return origin is None or urlsplit(origin).netloc == request.headers.get("host")

    async def json_body(request: Request) -> dict:
        data = await request.body()
        if len(data) > MAX_BODY:
            raise BadInput(f"the request is larger than {MAX_BODY} bytes")
        if not data:
            return {}
        try:
            return json.loads(data)
        except ValueError:
            raise BadInput("the request is not JSON") from None

    async def page(request: Request) -> Response:
        _, cookie = session_of(request)
        resp = FileResponse(STATIC / "index.html", media_type="text/html", headers={"cache-control": "no-cache"})
        return finish(resp, request, cookie)

    async def course_png(request: Request) -> Response:
        png = await asyncio.to_thread(web.map.png)
        return Response(png, media_type="image/png", headers={"cache-control": "public, max-age=3600",
                                                              **SECURITY_HEADERS})

    async def course(request: Request) -> Response:
        return JSONResponse({**web.map.info(), "site": web.cfg.site, "speedup": web.book.speedup},
                            headers=SECURITY_HEADERS)

    async def list_rides(request: Request) -> Response:
        session, cookie = session_of(request)
        rides = [web.book.view(r) for r in web.book.session_rides(session)]
        return finish(JSONResponse({"rides": rides, "site": web.site_json()}), request, cookie)

    async def create_ride(request: Request) -> Response:
        if not same_origin(request):
            return error(403, "bad_origin", "requests from other sites are not accepted")
        session, cookie = session_of(request)
        body = None
        try:
            body = await json_body(request)
            ride = await web.request_ride(session, body)
            resp = JSONResponse({"ride": web.book.view(ride)})
        except BadInput as exc:
            code = "too_many_rides" if exc.field == "too_many_rides" else "bad_request"
            resp = error(429 if code == "too_many_rides" else 400, code, _sentence(str(exc)),
                         field=None if code == "too_many_rides" else exc.field)
        except Refused as exc:
            web.counters["rides_refused"] += 1
            resp = refusal(web, exc, body)
        except Unavailable as exc:
            resp = unreachable(exc)
        return finish(resp, request, cookie)

    async def cancel_ride(request: Request) -> Response:
        if not same_origin(request):
            return error(403, "bad_origin", "requests from other sites are not accepted")
        session, cookie = session_of(request)
        ride_id = request.path_params["ride_id"]
        try:
            ride = await web.cancel_ride(session, ride_id)
            resp = JSONResponse({"ride": web.book.view(ride)})
        except KeyError:
            resp = error(404, "not_your_ride", "This ride was not asked for from this browser, so it cannot be "
                         "cancelled here.", title="Not your ride.")
        except Refused as exc:
            resp = refusal(web, exc)
        except Unavailable as exc:
            resp = unreachable(exc)
        return finish(resp, request, cookie)

    async def dismiss_ride(request: Request) -> Response:
        if not same_origin(request):
            return error(403, "bad_origin", "requests from other sites are not accepted")
        session, cookie = session_of(request)
        ride = session.rides.get(request.path_params["ride_id"])
        if ride is None:
            return finish(error(404, "not_your_ride", "No such ride in this browser."), request, cookie)
        if not ride.ended:
            return finish(error(409, "not_ended", "A ride is shown until it has ended."), request, cookie)
        session.rides.pop(ride.ride_id, None)
        web.book.dirty = True
        return finish(JSONResponse({"ok": True}), request, cookie)

    async def locate(request: Request) -> Response:
        try:
            body = await json_body(request)
            lat, lon, acc = body.get("lat"), body.get("lon"), body.get("accuracy_m")
            if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in (lat, lon)):
                raise BadInput("send lat and lon in degrees")
            if acc is not None and not (isinstance(acc, int | float) and acc >= 0):
                raise BadInput("accuracy_m must be a number of metres")
        except BadInput as exc:
            return error(400, "bad_request", _sentence(str(exc)))
        return JSONResponse(web.map.locate(float(lat), float(lon), None if acc is None else float(acc)),
                            headers=SECURITY_HEADERS)

    async def reset(request: Request) -> Response:
        if not same_origin(request):
            return error(403, "bad_origin", "requests from other sites are not accepted")
        old = request.cookies.get(COOKIE)
        if old:
            web.book.forget_cookie(old)
        cookie, _ = web.book.new_session()
        return finish(JSONResponse({"ok": True}), request, cookie)

    async def make_link(request: Request) -> Response:
        if not same_origin(request):
            return error(403, "bad_origin", "requests from other sites are not accepted")
        session, cookie = session_of(request)
        token = web.book.make_link(session)
        return finish(JSONResponse({"path": f"/join/{token}", "expires_s": web.book.link_s}), request, cookie)

    async def join(request: Request) -> Response:
        joined = web.book.join(request.path_params["token"])
        if joined is None:
            return Response("This link has expired or was already used. Ask for a new one.", status_code=410,
                            media_type="text/plain", headers=SECURITY_HEADERS)
        return finish(RedirectResponse("/", status_code=303), request, joined[0])

    async def events(request: Request) -> Response:
        session, cookie = session_of(request)
        stream = Stream(session)
        web.hub.add(stream)
        snapshot = {"rides": [web.book.view(r) for r in web.book.session_rides(session)], "site": web.site_json(),
                    "server_time": time.time()}

        async def body():
            try:
                yield "retry: 2000\n\n" + sse("snapshot", snapshot)
                while not web.hub.closing.is_set():
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stream.wake.wait(), KEEPALIVE_S)
                    if web.hub.closing.is_set():
                        break
                    batch = stream.drain()
                    if not batch:
                        yield ": keepalive\n\n"
                        continue
                    web.counters["stream_messages"] += len(batch)
                    yield "".join(sse(kind, data) for kind, data in batch)
            finally:
                web.hub.remove(stream)

        resp = StreamingResponse(body(), media_type="text/event-stream",
                                 headers={"cache-control": "no-cache", "x-accel-buffering": "no"})
        return finish(resp, request, cookie)

    async def healthz(request: Request) -> Response:
        site = web.site
        return JSONResponse({"site": web.site_json(), "streams": web.hub.count() if web.hub else 0,
                             "sessions": len(web.book.by_cookie), "rides_followed": len(web.book.rides),
                             "carts_followed": site.followed_carts() if site is not None and site.ready else 0,
                             "counters": {**web.counters, **(getattr(site, "counters", {}) or {})}})

    @contextlib.asynccontextmanager
    async def lifespan(app):
        await web.start()
        try:
            yield
        finally:
            await web.stop()

    routes = [
        Route("/", page), Route("/course.png", course_png), Route("/api/course", course),
        Route("/api/rides", list_rides, methods=["GET"]), Route("/api/rides", create_ride, methods=["POST"]),
        Route("/api/rides/{ride_id}/cancel", cancel_ride, methods=["POST"]),
        Route("/api/rides/{ride_id}/dismiss", dismiss_ride, methods=["POST"]),
        Route("/api/locate", locate, methods=["POST"]),
        Route("/api/session/reset", reset, methods=["POST"]), Route("/api/session/link", make_link, methods=["POST"]),
        Route("/join/{token}", join), Route("/api/events", events), Route("/healthz", healthz),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    return Starlette(routes=routes, lifespan=lifespan)


def sse(kind: str, data: dict) -> str:
    """One server-sent event."""
    return f"event: {kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


def _sentence(text: str) -> str:
    text = text.strip()
    return (text[:1].upper() + text[1:]) if text else text
