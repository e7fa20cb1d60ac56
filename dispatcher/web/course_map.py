"""The course as the rider page shows it: places with readable names, the map image, and phone positions.

Frames (docs/architecture.md): course metres ``(x, y)``, x east (image right), y north (image up), origin at the
bottom-left corner of the grid. The map image is the terrain grid drawn at ``px_per_m`` pixels per metre, so
image pixel ``(u, v)`` (u right, v down) is course point ``x = u / px_per_m``, ``y = height_m - v / px_per_m``.
A phone's WGS84 position goes through the course's georeference (:mod:`planner.geo`).
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from planner import Course
from schemas import Location

MAX_IMAGE_PX = 2400  # the long side of the map image, at most
MIN_IMAGE_PX = 1200  # ... and at least (small courses are drawn larger)
LABEL_SHARE = 1 / 75  # label height as a share of the image's long side
NEAR_PATH_M = 30.0  # the dispatcher snaps a point within this distance of drivable ground (protocol §5.1)
HIDDEN_KINDS = ("charger",)  # places riders are not offered (carts' own places)


@dataclass(frozen=True)
class PlaceInfo:
    """A named place: ``name`` as on the wire (``tee-7``), ``label`` for people (``Tee 7``), course metres."""

    name: str
    label: str
    kind: str
    x: float
    y: float

    def to_json(self) -> dict:
        return {"name": self.name, "label": self.label, "kind": self.kind, "x": round(self.x, 2),
                "y": round(self.y, 2)}


def place_label(name: str) -> str:
    """A place name for people: ``tee-7`` -> ``Tee 7``, ``halfway-hut`` -> ``Halfway hut``."""
    words = [w for w in re.split(r"[-_ ]+", name) if w]
    if not words:
        return name
    return " ".join([words[0][:1].upper() + words[0][1:], *words[1:]])


def cart_label(cart_id: str | None) -> str | None:
    """A cart id for people: ``cart-03`` -> ``Cart 3`` (other ids are shown as they are)."""
    if cart_id is None:
        return None
    m = re.fullmatch(r"cart-0*(\d+)", cart_id)
    return f"Cart {m.group(1)}" if m else cart_id


KIND_ORDER = {"clubhouse": 0, "parking": 1, "tee": 3, "green": 4}  # other kinds (huts, ...) come between


def _sort_key(p: PlaceInfo):
    """Clubhouse, parking, other places, tees, greens; numbers in number order (tee-2, tee-2b, tee-10)."""
    m = re.fullmatch(r"(\D*)(\d+)(.*)", p.name)
    parts = (m.group(1), int(m.group(2)), m.group(3)) if m else (p.name, -1, "")
    return (KIND_ORDER.get(p.kind, 2), *parts)


class CourseMap:
    """Places, the rendered map and position checks for one course."""

    def __init__(self, course: Course):
        self.course = course
        self.width_m = course.width_m
        self.height_m = course.height_m
        long_m = max(self.width_m, self.height_m)
        self.px_per_m = min(MAX_IMAGE_PX / long_m, max(2.0, MIN_IMAGE_PX / long_m))
        places = []
        for p in course.places.values():
            if p.kind in HIDDEN_KINDS:
                continue
            x, y = course.cell_to_xy(*p.cell)
            places.append(PlaceInfo(p.name, place_label(p.name), p.kind, x, y))
        self.places = sorted(places, key=_sort_key)
        self.by_name = {p.name: p for p in self.places}
        self._png: bytes | None = None

    # --- what the page needs -------------------------------------------------------------------------------
    def info(self) -> dict:
        """The course for the page: size in metres, places, and how the map image maps onto course metres."""
        w_px, h_px = self.image_size()
        title = "Fairway demo course" if self.course.name == "default" else place_label(self.course.name)
        return {"name": self.course.name, "title": title, "description": self.course.description,
                "width_m": self.width_m, "height_m": self.height_m,
                "map": {"url": "course.png", "width_px": w_px, "height_px": h_px, "px_per_m": self.px_per_m},
                "places": [p.to_json() for p in self.places]}

    def label(self, loc: Location | None) -> str:
        """How a Location reads on the page."""
        if loc is None:
            return "-"
        if loc.place is not None:
            p = self.by_name.get(loc.place)
            return p.label if p else loc.place
        if loc.x is not None:
            return f"map point ({loc.x:.0f} m, {loc.y:.0f} m)"
        return "your location"

    def point(self, loc: Location | None) -> tuple[float, float] | None:
        """Course metres of a Location (None for an unknown place name)."""
        if loc is None:
            return None
        if loc.place is not None:
            p = self.by_name.get(loc.place)
            return (p.x, p.y) if p else None
        if loc.x is not None:
            return (float(loc.x), float(loc.y))
        x, y = self.course.latlon_to_xy(loc.lat, loc.lon)
        return (float(x), float(y))

    def location_json(self, loc: Location | None) -> dict | None:
        if loc is None:
            return None
        pt = self.point(loc)
        out = {"label": self.label(loc), "name": loc.place}
        if pt is not None:
            out["x"], out["y"] = round(pt[0], 2), round(pt[1], 2)
        return out

    def nearest_place(self, x: float, y: float) -> tuple[PlaceInfo, float] | None:
        if not self.places:
            return None
        best = min(self.places, key=lambda p: (p.x - x) ** 2 + (p.y - y) ** 2)
        return best, math.hypot(best.x - x, best.y - y)

    # --- where I am ------------------------------------------------------------------------------------------
    def locate(self, lat: float, lon: float, accuracy_m: float | None = None) -> dict:
        """A phone's position (WGS84 degrees) on the course: course metres, whether it is inside, the nearest
        place, and a message for the rider when the position cannot be used as a pickup."""
        if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
            return {"inside": False, "message": "Your phone gave a position that is not a latitude and longitude."}
        x, y = (float(v) for v in self.course.latlon_to_xy(lat, lon))
        out: dict = {"x": round(x, 2), "y": round(y, 2), "lat": lat, "lon": lon, "accuracy_m": accuracy_m}
        near = self.nearest_place(x, y)
        if near is not None:
            out["nearest"] = {**near[0].to_json(), "distance_m": round(near[1], 1)}
        if not self.course.contains_xy(x, y):
            dx = max(0.0, -x, x - self.width_m)
            dy = max(0.0, -y, y - self.height_m)
            away = math.hypot(dx, dy)
            out["inside"] = False
            out["message"] = (f"You are {_distance_words(away)} outside the course, so a cart cannot come to you "
                              f"there. Choose your pickup from the list or tap it on the map.")
            return out
        out["inside"] = True
        if accuracy_m is not None and accuracy_m > 50:
            out["message"] = (f"Your phone knows where you are only to within {_distance_words(accuracy_m)}; "
                              f"check the pin on the map, or choose the nearest place"
                              + (f" ({near[0].label})." if near else "."))
        elif not self._near_drivable(x, y):
            out["message"] = (f"You are more than {NEAR_PATH_M:.0f} m from any ground a cart can drive on; "
                              f"walk to a cart path or choose a place" + (f" such as {near[0].label}." if near else "."))
        return out

    def _near_drivable(self, x: float, y: float) -> bool:
        row, col = self.course.xy_to_cell(x, y)
        r = int(math.ceil(NEAR_PATH_M / self.course.resolution_m))
        r0, r1 = max(0, row - r), min(self.course.rows, row + r + 1)
        c0, c1 = max(0, col - r), min(self.course.cols, col + r + 1)
        return bool(np.isfinite(self.course.cost[r0:r1, c0:c1]).any())

    # --- the map image --------------------------------------------------------------------------------------
    def image_size(self) -> tuple[int, int]:
        return (max(1, round(self.width_m * self.px_per_m)), max(1, round(self.height_m * self.px_per_m)))

    def to_px(self, x: float, y: float) -> tuple[float, float]:
        """Course metres -> map image pixels (u right, v down)."""
        return x * self.px_per_m, (self.height_m - y) * self.px_per_m

    def png(self) -> bytes:
        """The course map as a PNG: terrain in its colours, place names drawn in (made once, then cached)."""
        if self._png is None:
            self._png = self._render()
        return self._png

    def _render(self) -> bytes:
        lut = np.zeros((256, 3), dtype=np.uint8)
        for t in self.course.terrains:
            lut[t.id] = t.color
        rgb = lut[self.course.terrain]
        img = Image.fromarray(rgb, "RGB").resize(self.image_size(), Image.Resampling.NEAREST)
        draw = ImageDraw.Draw(img)
        size = max(12, round(max(img.size) * LABEL_SHARE))
        font = ImageFont.load_default(size=size)
        w_px, h_px = img.size
        taken: list[tuple[float, float, float, float]] = []
        for p in self.places:
            u, v = self.to_px(p.x, p.y)
            text_w = draw.textlength(p.label, font=font)
            gap = 0.9 * size
            # right, left, above, below the place: the first that stays on the image and clear of other labels,
            # else the first on the image, else the first moved onto it
            spots = [(u + gap, v - size / 2), (u - gap - text_w, v - size / 2), (u - text_w / 2, v - gap - size),
                     (u - text_w / 2, v + gap)]
            boxes = [(lx - 2, ty - 2, lx + text_w + 2, ty + size + 2) for lx, ty in spots]
            on = [b for b in boxes if b[0] >= 0 and b[1] >= 0 and b[2] <= w_px and b[3] <= h_px]
            clear = [b for b in on if not any(_overlap(b, t) for t in taken)]
            box = (clear or on or [boxes[0]])[0]
            if not on:
                dx = max(0.0, -box[0]) - max(0.0, box[2] - w_px)
                dy = max(0.0, -box[1]) - max(0.0, box[3] - h_px)
                box = (box[0] + dx, box[1] + dy, box[2] + dx, box[3] + dy)
            left, top = box[0] + 2, box[1] + 2
            taken.append(box)
            draw.text((left, top + size / 2), p.label, font=font, anchor="lm", fill=(255, 255, 255),
                      stroke_width=max(2, size // 6), stroke_fill=(20, 20, 20))
        buf = io.BytesIO()
        img.save(buf, format="PNG", optimize=True)
        return buf.getvalue()


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _distance_words(m: float) -> str:
    if m >= 1000:
        return f"{m / 1000:.1f} km"
    return f"{max(1, round(m))} m"
