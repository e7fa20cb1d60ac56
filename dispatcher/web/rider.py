"""A rider's browser without the browser: fleet-web's JSON API over HTTP, keeping the session cookie.

``fleet-demo`` sends its generated riders through it (so that they show up on the page: :meth:`WebRider.join_link`
gives a one-time link that lets a real browser join their session), and tests use it. It mirrors the request and
cancel calls of :class:`dispatcher.ride_cli.Client` and raises the same ``Refused`` and ``Unavailable``.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from http.cookiejar import CookieJar

from schemas import REJECT_CODES, Location, RideAccepted, RideRejected

from ..ride_cli import Refused, Unavailable


class WebRider:
    """One browser session on a fleet-web server (``base_url`` like ``http://127.0.0.1:8080/``)."""

    def __init__(self, base_url: str, timeout: float = 15.0):
        self.base = base_url.rstrip("/")
        self.timeout = timeout
        self.cookies = CookieJar()
        self.opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(self.cookies))

    def call(self, method: str, path: str, body: dict | None = None) -> dict:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method,
                                     headers={"content-type": "application/json"} if data else {})
        try:
            with self.opener.open(req, timeout=self.timeout) as resp:
                return json.loads(resp.read() or b"{}")
        except urllib.error.HTTPError as exc:
            try:
                err = json.loads(exc.read()).get("error") or {}
            except ValueError:
                err = {}
            code, message = err.get("code", f"http_{exc.code}"), err.get("message") or f"HTTP {exc.code}"
            if exc.code == 503 or code == "site_unreachable":
                raise Unavailable(message) from None
            names = [s["name"] for s in err.get("suggestions", []) if isinstance(s, dict) and "name" in s]
            wire_code = code if code in REJECT_CODES else "not_cancellable" if code == "not_your_ride" else "bad_request"
            raise Refused(RideRejected(code=wire_code, message=message[:1000], suggestions=tuple(names))) from None
        except (urllib.error.URLError, OSError) as exc:
            raise Unavailable(f"fleet-web at {self.base} did not answer: {exc}") from None

    def request(self, pickup: Location, dropoff: Location, passengers: int = 1, request_id: str | None = None,
                rider: str | None = None) -> RideAccepted:
        """Ask for a ride as the page does, with the rider's name (``rider``, shown in the operator's view; the
        page's own form has no name field and sends none)."""
        body = {"pickup": pickup.to_wire(), "dropoff": dropoff.to_wire(), "passengers": passengers}
        if rider:
            body["rider"] = rider
        if request_id:
            body["request_id"] = request_id
        view = self.call("POST", "/api/rides", body)["ride"]
        return RideAccepted(request_id=request_id or view["ride_id"], ride_id=view["ride_id"], state=view["state"],
                            cart_id=view["cart_id"], eta_s=view["eta_s"], queue_position=view["queue_position"])

    def cancel(self, ride_id: str, reason: str | None = None) -> dict:
        """Cancel one of this session's rides (the page gives no reason: ``reason`` is ignored)."""
        return self.call("POST", f"/api/rides/{ride_id}/cancel")["ride"]

    def rides(self) -> list[dict]:
        return self.call("GET", "/api/rides")["rides"]

    def join_link(self) -> str:
        """A one-time link (valid 10 minutes) that lets a browser see and control this session's rides."""
        return self.base + self.call("POST", "/api/session/link")["path"]
