"""A picture of a course for an operator: terrain, named places, optional routes, legend, scale and attribution.

    image = render_course(course, routes=[("clubhouse -> tee-5", waypoints)])
    image.save("course.png")

Pure (Pillow and numpy). Routes are (label, (K, 2) array of course metres x east, y north); the caller plans them.
Pixels: a cell (row, col) covers pixels [col * scale, (col + 1) * scale) across, [row * scale, ...) down.
"""

from __future__ import annotations

import math
import textwrap

import numpy as np
from PIL import Image, ImageDraw, ImageFont

ROUTE_COLOURS = ("#e6194b", "#4363d8", "#f58231", "#911eb4", "#00a3a3", "#f032e6", "#9a6324", "#000075")
MARKERS = {  # kind -> (fill, outline, shape)
    "tee": ("#ffffff", "#1f3d0c", "circle"),
    "green": ("#103010", "#ffffff", "circle"),
    "clubhouse": ("#d62728", "#ffffff", "square"),
    "parking": ("#1f5fbf", "#ffffff", "square"),
    "charger": ("#ffd700", "#000000", "diamond"),
}
OTHER_MARKER = ("#808080", "#ffffff", "circle")


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
        return ImageFont.load_default()


def _rgb(hex_colour: str) -> tuple[int, int, int]:
    return tuple(int(hex_colour[i : i + 2], 16) for i in (1, 3, 5))


def window(course, x0: float, y0: float, x1: float, y1: float):
    """The part of ``course`` between course metres (x0, y0) and (x1, y1) as a course of its own, and the (dx, dy)
    metres to subtract from the original's coordinates (routes, marks) to draw them on it."""
    from .course import Course
    from .geo import GeoReference

    res = course.resolution_m
    c0, c1 = max(int(math.floor(min(x0, x1) / res)), 0), min(int(math.ceil(max(x0, x1) / res)), course.cols)
    r0 = max(course.rows - int(math.ceil(max(y0, y1) / res)), 0)
    r1 = min(course.rows - int(math.floor(min(y0, y1) / res)), course.rows)
    if c0 >= c1 or r0 >= r1:
        raise ValueError(f"the window ({x0}, {y0}) - ({x1}, {y1}) m misses the {course.width_m:.0f} x "
                         f"{course.height_m:.0f} m course")
    dx, dy = c0 * res, (course.rows - r1) * res
    lat, lon = course.xy_to_latlon(dx, dy)
    places = {n: type(p)(p.name, (p.cell[0] - r0, p.cell[1] - c0), p.kind, p.note) for n, p in course.places.items()
              if r0 <= p.cell[0] < r1 and c0 <= p.cell[1] < c1}
    sub = Course(name=course.name, resolution_m=res, terrain=course.terrain[r0:r1, c0:c1], terrains=course.terrains,
                 georef=GeoReference(lat, lon, course.georef.rotation_deg), places=places,
                 description=course.description, source=course.source, attribution=course.attribution)
    return sub, (dx, dy)


def render_course(course, routes=(), scale: int | None = None, title: str | None = None,
                  max_px: int = 2400, labels: bool = True, marks=()) -> Image.Image:
    """The course as an RGB image (``scale`` pixels per cell; default: the longer side near ``max_px``).

    ``routes``: (label, (K, 2) course metres) drawn in colours with an arrow at the end; ``marks``: (x, y, text)
    in course metres ringed in red (e.g. what ``fleet-course check`` found)."""
    if scale is None:
        scale = max(1, min(8, max_px // max(course.rows, course.cols)))
    s = int(scale)
    lut = np.zeros((256, 3), dtype=np.uint8)
    for t in course.terrains:
        lut[t.id] = t.color
    rgb = lut[course.terrain]
    rgb = np.repeat(np.repeat(rgb, s, axis=0), s, axis=1)
    base = Image.fromarray(rgb, "RGB")
    w, h = base.size
    k = max(1.0, min(w, h) / 700)  # text and marker size grow with the picture
    font = _font(round(12 * k))
    small = _font(round(10 * k))
    big = _font(round(17 * k))
    draw = ImageDraw.Draw(base)

    def px(x, y):
        return (np.asarray(x) / course.resolution_m * s, (course.rows - np.asarray(y) / course.resolution_m) * s)

    route_info = []
    for i, (label, wp) in enumerate(routes):
        pts = np.asarray(wp, dtype=float).reshape(-1, 2)
        colour = ROUTE_COLOURS[i % len(ROUTE_COLOURS)]
        xs, ys = px(pts[:, 0], pts[:, 1])
        line = list(zip(xs.tolist(), ys.tolist(), strict=True))
        if len(line) > 1:
            draw.line(line, fill="#ffffff", width=max(3, round(6 * k)), joint="curve")
            draw.line(line, fill=colour, width=max(2, round(3.5 * k)), joint="curve")
        r = 4 * k
        x0, y0 = line[0]
        draw.ellipse((x0 - r, y0 - r, x0 + r, y0 + r), fill=colour, outline="#ffffff")
        if len(line) > 1:
            _arrow(draw, line, colour, 9 * k)
        length = float(np.sum(np.hypot(*np.diff(pts, axis=0).T))) if len(pts) > 1 else 0.0
        route_info.append((label, colour, length))

    taken: list[tuple[float, float, float, float]] = []
    for x, y, text in marks:
        cx, cy = (float(v) for v in px(x, y))
        r = 9 * k
        draw.ellipse((cx - r, cy - r, cx + r, cy + r), outline="#ff0000", width=max(2, round(2.5 * k)))
        box = draw.textbbox((cx + r + 2 * k, cy - r), text, font=font, stroke_width=2)
        draw.text((cx + r + 2 * k, cy - r), text, font=font, fill="#c00000", stroke_width=2, stroke_fill="#ffffff")
        taken.append(box)
    placed = []
    for p in course.places.values():
        cx, cy = (p.cell[1] + 0.5) * s, (p.cell[0] + 0.5) * s
        fill, outline, shape = MARKERS.get(p.kind, OTHER_MARKER)
        r = 4.5 * k
        if shape == "circle":
            draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=fill, outline=outline, width=max(1, round(k)))
        elif shape == "square":
            draw.rectangle((cx - r, cy - r, cx + r, cy + r), fill=fill, outline=outline, width=max(1, round(k)))
        else:
            draw.polygon([(cx, cy - r * 1.3), (cx + r, cy), (cx, cy + r * 1.3), (cx - r, cy)], fill=fill,
                         outline=outline)
        taken.append((cx - r, cy - r, cx + r, cy + r))
        placed.append((p, cx, cy, r))
    if labels:
        for p, cx, cy, r in sorted(placed, key=lambda m: (m[0].kind != "clubhouse", m[0].name)):
            box = draw.textbbox((0, 0), p.name, font=font, stroke_width=2)
            tw, th = box[2] - box[0], box[3] - box[1]
            gap = r + 2 * k
            spots = [(cx + gap, cy - th / 2), (cx - gap - tw, cy - th / 2), (cx - tw / 2, cy - gap - th),
                     (cx - tw / 2, cy + gap), (cx + gap, cy - th - gap / 2), (cx + gap, cy + gap / 2),
                     (cx - gap - tw, cy - th - gap / 2), (cx - gap - tw, cy + gap / 2),
                     (cx + gap, cy - 2 * th), (cx + gap, cy + th), (cx - gap - tw, cy - 2 * th),
                     (cx - gap - tw, cy + th)]
            best = None
            for lx, ly in spots:
                rect = (lx, ly, lx + tw, ly + th)
                if rect[0] < 0 or rect[1] < 0 or rect[2] > w or rect[3] > h:
                    continue
                if not any(_overlap(rect, t) for t in taken):
                    best = rect
                    break
            if best is None:
                best = (cx + gap, cy - th / 2, cx + gap + tw, cy + th / 2)
            taken.append(best)
            draw.text((best[0] - box[0], best[1] - box[1]), p.name, font=font, fill="#000000", stroke_width=2,
                      stroke_fill="#ffffff")
    _scale_bar(draw, course, s, k, w, h, small)
    _north_arrow(draw, course, k, w, small)
    return _with_legend(base, course, route_info, title, k, font, small, big)


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _arrow(draw, line, colour, size) -> None:
    (x0, y0), (x1, y1) = line[-2], line[-1]
    for j in range(len(line) - 2, -1, -1):  # a direction from far enough back to be steady
        x0, y0 = line[j]
        if math.hypot(x1 - x0, y1 - y0) >= size:
            break
    a = math.atan2(y1 - y0, x1 - x0)
    tip = (x1, y1)
    left = (x1 - size * math.cos(a - 0.45), y1 - size * math.sin(a - 0.45))
    right = (x1 - size * math.cos(a + 0.45), y1 - size * math.sin(a + 0.45))
    draw.polygon([tip, left, right], fill=colour, outline="#ffffff")


def _scale_bar(draw, course, s, k, w, h, font) -> None:
    metres_per_px = course.resolution_m / s
    target = 0.18 * w * metres_per_px
    step = 10 ** math.floor(math.log10(target))
    length_m = max(m * step for m in (1, 2, 5) if m * step <= target)
    bar = length_m / metres_per_px
    x0, y0 = 12 * k, h - 14 * k
    draw.rectangle((x0 - 4 * k, y0 - 16 * k, x0 + bar + 40 * k, y0 + 8 * k), fill="#ffffff")
    draw.rectangle((x0, y0 - 3 * k, x0 + bar, y0 + 3 * k), fill="#000000")
    draw.text((x0 + bar + 5 * k, y0 - 8 * k), f"{length_m:g} m", font=font, fill="#000000")
    draw.text((x0, y0 - 16 * k), "0", font=font, fill="#000000")


def _north_arrow(draw, course, k, w, font) -> None:
    # Grid up is the bearing rotation_deg: north is rotation_deg counter-clockwise from up on the picture.
    a = math.radians(-course.georef.rotation_deg)
    cx, cy, r = w - 26 * k, 30 * k, 14 * k
    draw.rounded_rectangle((cx - r - 4 * k, cy - r - 4 * k, cx + r + 4 * k, cy + r + 16 * k), radius=6 * k,
                           fill="#ffffff", outline="#000000")
    tip = (cx + r * math.sin(a), cy - r * math.cos(a))
    tail = (cx - 0.6 * r * math.sin(a), cy + 0.6 * r * math.cos(a))
    draw.line([tail, tip], fill="#000000", width=max(2, round(2 * k)))
    draw.polygon([tip, (tip[0] - 5 * k * math.cos(a) - 6 * k * math.sin(a), tip[1] - 5 * k * math.sin(a) + 6 * k * math.cos(a)),
                  (tip[0] + 5 * k * math.cos(a) - 6 * k * math.sin(a), tip[1] + 5 * k * math.sin(a) + 6 * k * math.cos(a))],
                 fill="#000000")
    draw.text((cx - 4 * k, cy + r + 1 * k), "N", font=font, fill="#000000")


def _with_legend(base: Image.Image, course, route_info, title, k, font, small, big) -> Image.Image:
    """The map with a strip below: title, terrain classes on the map, place kinds, routes, attribution."""
    w, h = base.size
    used = set(np.unique(course.terrain).tolist())
    terrains = [t for t in course.terrains if t.id in used]
    pad = 10 * k
    row_h = 20 * k
    col_w = 190 * k
    per_row = max(1, int((w - 2 * pad) // col_w))
    items = [("terrain", t.name + ("" if t.passable else " (impassable)"), t.color) for t in terrains]
    kinds = sorted({p.kind for p in course.places.values()})
    items += [("place", kind, kind) for kind in kinds]
    items += [("route", f"{label}: {length:.0f} m", colour) for label, colour, length in route_info]
    n_rows = -(-len(items) // per_row)
    chars = max(40, int((w - 2 * pad) / (6.2 * k)))
    attribution = textwrap.wrap(course.attribution, chars) if course.attribution else []
    legend_h = int(pad + 26 * k + n_rows * row_h + len(attribution) * 14 * k + 2 * pad)
    out = Image.new("RGB", (w, h + legend_h), "#ffffff")
    out.paste(base, (0, 0))
    d = ImageDraw.Draw(out)
    y = h + pad
    head = title if title is not None else f"{course.name}: {course.width_m:.0f} x {course.height_m:.0f} m, " \
        f"{course.resolution_m:g} m per cell, {len(course.places)} place{'' if len(course.places) == 1 else 's'}"
    d.text((pad, y), head, font=big, fill="#000000")
    y += 26 * k
    for i, (what, text, colour) in enumerate(items):
        x = pad + (i % per_row) * col_w
        yy = y + (i // per_row) * row_h
        sw = 14 * k
        if what == "terrain":
            d.rectangle((x, yy + 2 * k, x + sw, yy + 2 * k + sw * 0.8), fill=tuple(colour), outline="#000000")
        elif what == "place":
            fill, _outline, shape = MARKERS.get(colour, OTHER_MARKER)
            r = 5 * k
            cx, cy = x + sw / 2, yy + 2 * k + sw * 0.4
            if shape == "square":
                d.rectangle((cx - r, cy - r, cx + r, cy + r), fill=fill, outline="#000000")
            elif shape == "diamond":
                d.polygon([(cx, cy - r * 1.3), (cx + r, cy), (cx, cy + r * 1.3), (cx - r, cy)], fill=fill,
                          outline="#000000")
            else:
                d.ellipse((cx - r, cy - r, cx + r, cy + r), fill=fill, outline="#000000")
            text = f"place: {text}"
        else:
            d.line((x, yy + 9 * k, x + sw, yy + 9 * k), fill=_rgb(colour), width=max(2, round(3.5 * k)))
        d.text((x + sw + 5 * k, yy), text, font=font, fill="#000000")
    y += n_rows * row_h + pad / 2
    for line in attribution:
        d.text((pad, y), line, font=small, fill="#333333")
        y += 14 * k
    return out
