"""The fleet on rerun: the operator's view, live (``--rerun-grpc``) or recorded (``--rrd``), and its layout.

The layout (a rerun *blueprint*) is sent with the data, so a viewer that connects to a running dispatcher and a
``.rrd`` opened later show the same thing (rerun's gRPC server keeps blueprint and static data for late viewers;
the file embeds the blueprint):

- left, large: **Course** (2-D): the map, named places, carts, routes of active orders, reservations and timed
  holds, open rides' pickups and drop-offs, near misses and incidents; the **legend** under it;
- right: **Rides and notices** (text log) and **Carts** (a table: mode, battery, where, ride and rider; the timed
  holds), and time series: rides waiting and near misses, the wait of waiting rides, route
  planning time, how busy the dispatcher's main loop is (share of wall time it spends working; on a loaded machine
  that includes waiting for a core) and the CPU of its whole process (zenoh and rerun threads too).

Entities, in map pixel coordinates (x = course x / resolution, y = rows - course y / resolution: the map image and
everything on it share one 2-D space; image y points down, so a heading is drawn with its sign flipped):

- ``/map``: SegmentationImage of terrain ids with an AnnotationContext naming each terrain (static);
  ``/places``: the named places with their names where they fit (see :func:`place_labels`: places within
  PLACE_GROUP_M share a label; a place a cart's label names, or whose name would overlap a cart's label or marker,
  has none); ``/places/names``: the same dots with every place's name, on hover;
- ``/fleet/carts``: per cart, in one row so that the parts never drift apart in a live view: a marker coloured by
  mode (see MODES) of a fixed size on screen, labelled with cart id and mode (carts whose labels would overlap
  share one, see :func:`cart_labels`), an arrow along its heading, and its true outline (2.4 x 1.2 m, seen when
  zoomed in);
- ``/fleet/routes``: the rest of every active order's route;
- ``/rides/pickups``, ``/rides/dropoffs``: where open rides start and end (ride, rider and place on hover);
- ``/traffic/reservations``: the future part of every planned trajectory; ``/traffic/holds``: timed holds
  (markers; their text on hover and in the Carts table); ``/traffic/near_misses``: the latest near misses;
- ``/incidents``: open incidents (a cart lost with a rider aboard): a red ring, its text on hover; the cart's label
  says ``INCIDENT: stranded rider``;
- ``/log/rides`` and ``/log/notices``: TextLog lines for the operator (see :func:`ride_line`);
- ``/panel/carts``: the Carts table (markdown); ``/legend``: an image of the legend, under the course (static);
- ``/metrics/*``: Scalars (units in the names: ``_s`` simulated seconds, ``_ms`` milliseconds, ``_pct`` percent).

Timeline: ``wall`` (unix time); the viewer follows the newest data (a recording opens at its end). Markers, lines and arrows have radii in UI points, so carts can be found at full
zoom-out. Each tick logs only what changed since the last one (positions, modes, routes, the reservation table at
most twice a second, open rides, incidents), walking the carts and the open rides only, never the finished rides the core keeps; the
whole picture is logged again every KEYFRAME_S, so a viewer that connects after the server dropped old data
(its memory limit) still sees everything. rerun is imported only when a sink is asked for, so a dispatcher
without ``--rrd``/``--rerun-grpc`` never loads it.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid

import numpy as np

from .words import AT_PLACE_M, MODES, mode_text, ride_event_text, ride_head
from .words import where_text as _where

log = logging.getLogger(__name__)

APP_ID = "fairway"
MODE_COLORS = {mode: rgb for mode, _, rgb in MODES}
OFFLINE = (95, 95, 95)  # a cart whose liveliness token is gone, or that has not reported yet
CART_HALF = np.array([1.2, 0.6])  # metres: half length, half width (the cart's true outline)
HEADING_M = 9.0  # length of the heading arrow, metres
LABEL_GROUP_M = 60.0  # carts in a chain of gaps below this (e.g. at the clubhouse) share one label
LABEL_MERGE_M = 200.0  # carts' labels that would overlap are merged into one if the carts are at most this far apart
PLACE_GROUP_M = 25.0  # places closer than this (chargers side by side) share one label
NEAR_PLACE_M = 60.0  # a labelled cart this close to a named place names it in its label (and hides its label)
# Where the viewer draws a label, in UI points, for the labelling rule (see label_boxes): the text centred under
# its point, about LABEL_CHAR_PT per character (plus LABEL_PAD_PT) wide and LABEL_H_PT high, LABEL_GAP_PT below the
# point; the viewer's light box around it is about 4 points larger on each side, and two boxes may touch as long as
# the texts do not (measured on the rerun 0.41 web viewer's screenshots). Boxes are turned into course metres at the
# scale the course view opens with in the smallest window it is made for (LABEL_VIEW_PT: the course view of a
# 1280 x 720 viewer): the rule does not depend on the screen a viewer has; a larger window only leaves more room.
LABEL_VIEW_PT = (840.0, 510.0)
LABEL_CHAR_PT, LABEL_PAD_PT, LABEL_H_PT, LABEL_GAP_PT = 6.2, 4.0, 16.0, 3.0
MARKER_PT = 8.0  # half the size of a cart's marker with its rim, UI points
PLACE_ORDER = ("clubhouse", "halfway_hut", "parking", "tee", "green")  # whose name is kept first; then the rest
COLUMNS = (1.55, 1.0)  # the layout's shares: course and legend | log, carts table and time series (the course,
LEFT_ROWS = (4.6, 1.0)  # 1000 x 720 m, then fills its view's height in a 16:9 window); course | legend
KEYFRAME_S = 10.0  # everything is logged again this often (wall seconds)
CLOSE_S = 3.0  # at most this long to flush the sinks when the dispatcher stops (wall seconds)
METRICS_S = 1.0  # time series and the Carts table at most this often (wall seconds)
TRAFFIC_S = 0.5  # the reservation table (long trajectories, often revised) at most this often (wall seconds)
LABELS_S = 0.5  # carts are regrouped for their labels at most this often, unless a mode changes (wall seconds)
ORDER_COLORS = {"ride": (0, 230, 255), "charge": (255, 230, 40)}
OTHER_ORDER = (235, 235, 235)  # park and make-way orders
PICKUP = (40, 255, 120)
DROPOFF = (255, 70, 200)
HOLD = (205, 120, 255)
NEAR_MISS = (255, 40, 40)
PLACE = (20, 20, 20)
RIM = (15, 15, 15)
NEAR_MISSES_SHOWN = 20
CLOSED_AREA = (255, 60, 60)  # an operator's closed area (outline)
SLOW_ZONE = (255, 170, 40)  # an operator's slow zone (outline)


def _ui(radius: float):
    """A radius in UI points (the same size on screen whatever the zoom)."""
    import rerun as rr

    return rr.components.Radius.ui_points(radius)


def where_text(course, x: float, y: float) -> str:
    """``at tee-7`` or ``85 m from tee-7``: the nearest named place of ``course`` to course metres (x, y)."""
    near = course.nearest_place(x, y)
    return _where(near[0].name, near[1]) if near else f"({x:.0f}, {y:.0f}) m"


def ride_line(ride, event, speedup: float, now: float) -> str | None:
    """The Rides log's line for a ride event (None for steps that follow another at once, see
    :func:`dispatcher.words.ride_event_text`): who, from where to where, which cart, the wait; simulated
    seconds. ``ride`` may be None (a ride no longer in memory)."""
    waited = rode = None
    had_cart = False
    if ride is not None:
        picked = next((t for s, t in ride.history if s == "boarding"), None)
        waited = ((picked if picked is not None else now) - ride.created_ts) * speedup
        rode = (now - picked) * speedup if picked is not None else None
        had_cart = any(s == "assigned" for s, _ in ride.history[:-1])
    text = ride_event_text(event.state, event.cart_id, event.eta_s, event.reason, waited, rode, had_cart)
    if text is None:
        return None
    if ride is None:
        return f"{event.ride_id}: {text}"
    return f"{ride_head(ride.ride_id, ride.rider, ride.pickup, ride.dropoff, ride.passengers)}: {text}"


def blueprint(course, legend_size: tuple[int, int] | None = None):
    """The operator's layout: the course large on the left with the legend under it; log, carts table and time
    series on the right. The viewer follows the newest data."""
    import rerun.blueprint as rrb
    from rerun.blueprint.encodings import TextLogColumn, TextLogColumnKind, TimelineColumn

    w, h = course.cols, course.rows
    course_view = rrb.Spatial2DView(
        origin="/", name="Course",
        contents=["/map", "/places/**", "/controls/**", "/fleet/**", "/rides/**", "/traffic/**", "/incidents"],
        background=(24, 24, 24), visual_bounds=rrb.VisualBounds2D(x_range=[0.0, float(w)], y_range=[0.0, float(h)]))
    lh, lw = legend_image(course).shape[:2] if legend_size is None else legend_size[::-1]
    legend = rrb.Spatial2DView(origin="/legend", name="Legend", titlebar=False, background=(24, 24, 24),
                               visual_bounds=rrb.VisualBounds2D(x_range=[0.0, float(lw)], y_range=[0.0, float(lh)]))

    def series(name: str, *paths: str):
        return rrb.TimeSeriesView(origin="/metrics", name=name, contents=list(paths),
                                  plot_legend=rrb.PlotLegend(visible=len(paths) > 1))

    log_view = rrb.TextLogView(origin="/log", name="Rides and notices", columns=rrb.TextLogColumns(
        timeline_columns=[TimelineColumn("wall", visible=False)],  # too narrow to read: the clock is in the text
        text_log_columns=[TextLogColumn(TextLogColumnKind.EntityPath, visible=False),
                          TextLogColumn(TextLogColumnKind.LogLevel, visible=False),
                          TextLogColumn(TextLogColumnKind.Body)]))
    right = rrb.Vertical(
        rrb.Tabs(log_view, rrb.TextDocumentView(origin="/panel/carts", name="Carts"), active_tab=0),
        rrb.Horizontal(series("Waiting, near misses", "/metrics/rides_waiting", "/metrics/near_misses"),
                       series("Mean wait (sim. s)", "/metrics/wait_s")),
        rrb.Horizontal(series("Route planning (ms)", "/metrics/planning_ms"),
                       series("Loop busy, CPU (%)", "/metrics/loop_busy_pct", "/metrics/process_cpu_pct")),
        row_shares=[1.6, 1.0, 1.0])
    left = rrb.Vertical(course_view, legend, row_shares=list(LEFT_ROWS))
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=list(COLUMNS)),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed", timeline="wall", play_state="following"),
                         auto_views=False, auto_layout=False)


def legend_image(course) -> np.ndarray:
    """The legend as a wide RGB image (about 1000 x 200 pixels): cart modes, the symbols of the course view, the
    course's terrain classes."""
    from PIL import Image, ImageDraw, ImageFont

    font = ImageFont.load_default(size=15)
    carts = [("dot", rgb, text) for _, text, rgb in MODES] + [("dot", OFFLINE, "offline / no report yet")]
    course_marks = [("line", ORDER_COLORS["ride"], "route of a ride order"),
                    ("line", ORDER_COLORS["charge"], "route to a charger"),
                    ("line", OTHER_ORDER, "parking, making way"), ("thin", (255, 255, 255), "reserved way ahead"),
                    ("small", HOLD, "timed hold (hover: who, how long)"), ("dot", PICKUP, "pickup of an open ride"),
                    ("dot", DROPOFF, "drop-off of an open ride")]
    more = [("small", NEAR_MISS, "near miss"), ("ring", (255, 0, 0), "incident"), ("place", PLACE, "named place"),
            ("box_outline", MODE_COLORS["driving"], "cart's true size (zoom in)"),
            ("area", CLOSED_AREA, "closed area (operator)"), ("area", SLOW_ZONE, "slow zone (operator)")]
    drivable = [("box", t.color, t.name.replace("_", " ")) for t in course.terrains if t.passable]
    blocked = [("box", t.color, t.name.replace("_", " ")) for t in course.terrains if not t.passable]
    per_col = 7  # rows under a title
    columns = [(title if i == 0 else "", rows[i:i + per_col])
               for title, rows in (("Carts: marker colour = mode", carts), ("Routes and rides", course_marks + more),
                                   ("Carts drive on", drivable), ("No carts on", blocked))
               for i in range(0, len(rows), per_col)]
    line_h, pad, gap = 22, 10, 26
    probe = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    widths = [max([probe.textlength(title, font=font)] + [30 + probe.textlength(t, font=font) for _, _, t in rows])
              for title, rows in columns]
    rows_n = max(len(rows) for _, rows in columns)
    img = Image.new("RGB", (int(sum(widths) + gap * (len(columns) - 1) + 2 * pad), pad * 2 + line_h * (rows_n + 1)),
                    (24, 24, 24))
    draw = ImageDraw.Draw(img)
    x0 = pad
    for (title, rows), width in zip(columns, widths, strict=True):
        draw.text((x0, pad), title, fill=(255, 255, 255), font=font)
        for i, (kind, rgb, text) in enumerate(rows, 1):
            y = pad + i * line_h
            cy = y + line_h // 2
            if kind == "dot":
                draw.ellipse((x0 + 5, cy - 6, x0 + 17, cy + 6), fill=rgb)
            elif kind == "small":
                draw.ellipse((x0 + 7, cy - 4, x0 + 15, cy + 4), fill=rgb)
            elif kind == "ring":
                draw.ellipse((x0 + 1, cy - 10, x0 + 21, cy + 10), outline=rgb, width=3)
            elif kind == "place":
                draw.ellipse((x0 + 8, cy - 3, x0 + 14, cy + 3), fill=rgb, outline=(210, 210, 210))
            elif kind in ("line", "thin"):
                draw.line((x0, cy, x0 + 22, cy), fill=rgb, width=3 if kind == "line" else 1)
            elif kind == "area":
                draw.rectangle((x0 + 1, cy - 7, x0 + 21, cy + 7), outline=rgb, width=2)
            elif kind == "box_outline":
                draw.rectangle((x0 + 1, cy - 5, x0 + 21, cy + 5), outline=rgb, width=1)
            elif kind == "box":
                draw.rectangle((x0 + 3, cy - 7, x0 + 19, cy + 7), fill=tuple(rgb), outline=(200, 200, 200))
            draw.text((x0 + 30, y + 3), text, fill=(225, 225, 225), font=font)
        x0 += int(width) + gap
    return np.asarray(img)


class FleetViz:
    """Logs the dispatcher's view to an .rrd file and/or a gRPC server bound to 127.0.0.1, with its blueprint."""

    def __init__(self, course, rrd_path: str | None = None, grpc: tuple[str, int] | None = None,
                 speedup: float = 1.0):
        import rerun as rr

        self.rr = rr
        self.course = course
        self.res = course.resolution_m
        self.speedup = speedup
        self.rec = rr.RecordingStream(APP_ID, recording_id=uuid.uuid4())
        sinks = []
        if rrd_path:
            sinks.append(rr.FileSink(str(rrd_path)))
        self.grpc_uri = None
        if grpc:
            host, port = grpc
            sink = rr.GrpcServerSink(bind_ip=host, port=int(port))
            self.grpc_uri = sink.uri
            sinks.append(sink)
        if not sinks:
            raise ValueError("FleetViz needs an rrd path or a gRPC address")
        self.rec.set_sinks(*sinks)
        self.rec.send_blueprint(blueprint(course), make_active=True, make_default=True)
        self._seen: dict[str, object] = {}  # what was logged last, per entity group
        self._next_keyframe = 0.0
        self._next_metrics = 0.0
        self._next_traffic = 0.0
        self._near_seen = 0
        self._notice_seen = 0
        self._plans_seen = 0
        self._busy = None  # (wall, loop_busy_s, process_time) at the last metrics sample
        self._holds: list[str] = []  # the timed holds' texts, for the Carts table
        self._labels = None  # (texts, regroup after, cart labels, place labels): regrouped every LABELS_S
        self._now = 0.0
        self._log_static()
        if self.grpc_uri:
            log.info("rerun: live view at %s (watch it with: fleet-view %s)", self.grpc_uri, self.grpc_uri)

    # --- frames -----------------------------------------------------------------------------------------------
    def px(self, x, y):
        """Course metres -> map pixel coordinates."""
        return np.asarray(x, dtype=float) / self.res, self.course.rows - np.asarray(y, dtype=float) / self.res

    def _pts(self, xy) -> np.ndarray:
        a = np.asarray(xy, dtype=float).reshape(-1, 2)
        px, py = self.px(a[:, 0], a[:, 1])
        return np.column_stack([px, py])

    def _changed(self, key: str, value, force: bool) -> bool:
        """True (and remembered) when ``value`` differs from what was logged last under ``key``."""
        if not force and key in self._seen and _same(self._seen[key], value):
            return False
        self._seen[key] = value
        return True

    # --- static -----------------------------------------------------------------------------------------------
    def _log_static(self) -> None:
        rr, course = self.rr, self.course
        classes = [(t.id, t.name, t.color) for t in course.terrains]
        self.rec.log("/map", rr.AnnotationContext(classes), rr.SegmentationImage(course.terrain, draw_order=0.0),
                     static=True)
        self.rec.log("/legend", rr.Image(legend_image(course)), static=True)
        self._places = list(course.places.values())
        self._place_pts = self._pts([course.cell_to_xy(*p.cell) for p in self._places]) if self._places else None
        self._place_xy = np.array([course.cell_to_xy(*p.cell) for p in self._places]).reshape(-1, 2)
        self._place_rank = [PLACE_ORDER.index(p.kind) if p.kind in PLACE_ORDER else len(PLACE_ORDER)
                            for p in self._places]

    def _log_places(self, labels: tuple[str, ...] | None, force: bool) -> None:
        """The named places: the labels ``labels`` (None: every place's own, see :func:`place_labels`) and, drawn
        over them, the same dots with every place's name for hover (a name left out where carts' labels are)."""
        if self._place_pts is None:
            return
        if labels is None:
            labels = tuple(place_labels(self._place_xy, [p.name for p in self._places], self._place_rank,
                                        label_scale(self.course), np.zeros((0, 4))))
        if not self._changed("places", labels, force):
            return
        self.rec.log("/places", self.rr.Points2D(self._place_pts, radii=_ui(3.0), colors=PLACE, labels=list(labels),
                                                 show_labels=True, draw_order=12.0))
        if force or "place_names" not in self._seen:
            self._seen["place_names"] = True
            self.rec.log("/places/names", self.rr.Points2D(self._place_pts, radii=_ui(3.0), colors=PLACE,
                                                           labels=[p.name for p in self._places], show_labels=False,
                                                           draw_order=13.0))

    # --- events -----------------------------------------------------------------------------------------------
    def event(self, event, now: float, ride=None) -> None:
        """A ride event, as a line of the Rides log (``ride``: the core's record of it, for who and where)."""
        rr = self.rr
        self.rec.set_time("wall", timestamp=now)
        line = ride_line(ride, event, self.speedup, now)
        if line is None:
            return
        level = rr.TextLogLevel.WARN if event.state in ("stranded", "failed") else rr.TextLogLevel.INFO
        self.rec.log("/log/rides", rr.TextLog(f"{_clock(now)} {line}", level=level))

    # --- per tick ---------------------------------------------------------------------------------------------
    def log_tick(self, core, now: float) -> None:
        """Log what changed since the last tick (everything again every KEYFRAME_S)."""
        self.rec.set_time("wall", timestamp=now)
        self._now = now
        force = now >= self._next_keyframe
        if force:
            self._next_keyframe = now + KEYFRAME_S
        self._log_carts(core, force)
        self._log_routes(core, force)
        self._log_rides(core, force)
        traffic = getattr(core, "traffic", None)
        if traffic is not None:
            self._log_traffic(core, traffic, now, force)
        self._log_incidents(core, force)
        self._log_controls(core, force)
        self._log_notices(core)
        if now >= self._next_metrics or force:
            self._next_metrics = now + METRICS_S
            self._log_metrics(core, now)
            self._log_panel(core, traffic, now, force)

    def _log_carts(self, core, force: bool) -> None:
        rr = self.rr
        carts = sorted((c for c in core.carts.values() if c.xy is not None), key=lambda c: c.cart_id)
        incident = {i.cart_id: i.kind.replace("_", " ") for i in core.incidents.values()
                    if not i.resolved and i.cart_id}  # named in the cart's label (a label of its own would overlap)
        snapshot = tuple((c.cart_id, round(c.xy[0], 2), round(c.xy[1], 2), round(_heading(c), 2),
                          c.state.mode if c.state else None, c.online, incident.get(c.cart_id)) for c in carts)
        if not self._changed("carts", snapshot, force):
            return
        if not carts:
            self.rec.log("/fleet/carts", rr.Clear(recursive=False))
            self._log_places(None, force)
            return
        xy = np.array([c.xy for c in carts], dtype=float)
        centres = self._pts(xy)
        yaw = -np.array([_heading(c) for c in carts])  # image y points down
        modes = [c.state.mode if c.state else None for c in carts]
        colors = np.array([MODE_COLORS.get(m, OFFLINE) if c.online else OFFLINE
                           for c, m in zip(carts, modes, strict=True)], dtype=np.uint8)
        controls = getattr(core, "controls", None)
        texts = [f"{c.cart_id} {mode_text(m, c.online)}"
                 + ("" if controls is None or controls.in_service(c.cart_id) else " (out of service)")
                 + (f" INCIDENT: {incident[c.cart_id]}" if c.cart_id in incident else "")
                 for c, m in zip(carts, modes, strict=True)]
        key = tuple(texts)
        if self._labels is None or self._labels[0] != key or self._now >= self._labels[1]:
            self._labels = (key, self._now + LABELS_S, *self._cart_labels(xy, texts))
        labels, place_labels_ = list(self._labels[2]), self._labels[3]
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=float)
        local = corners[None] * (CART_HALF / self.res)[None, None, :]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        boxes = np.stack([local[..., 0] * c - local[..., 1] * s, local[..., 0] * s + local[..., 1] * c], -1)
        boxes += centres[:, None, :]
        vec = np.column_stack([np.cos(yaw), np.sin(yaw)]) * (HEADING_M / self.res)
        # One Points2D of 2n points: first a dark rim per cart, carrying the label (so the text is dark, legible
        # on the viewer's light label boxes, and sits below the marker), then the coloured marker on top of it.
        n = len(carts)
        self.rec.log("/fleet/carts",
                     rr.Points2D(np.vstack([centres, centres]),
                                 radii=np.concatenate([_ui([7.5] * n), _ui([5.5] * n)]),
                                 colors=np.vstack([np.tile(np.array(RIM, dtype=np.uint8), (n, 1)), colors]),
                                 labels=labels + [""] * n, show_labels=True,
                                 draw_order=30.0),
                     rr.Arrows2D(origins=centres, vectors=vec, radii=_ui(1.4), colors=colors, draw_order=29.0),
                     rr.LineStrips2D(boxes, colors=colors, radii=_ui(1.0), draw_order=28.0))
        self._log_places(place_labels_, force)

    def _cart_labels(self, xy: np.ndarray, texts: list[str]) -> tuple[list[str], tuple[str, ...]]:
        """The carts' labels (course metres ``xy``, one text per cart) and the places' labels (see
        :func:`cart_labels` and :func:`place_labels`)."""
        scale = label_scale(self.course)
        labels, named = cart_labels(xy, texts, scale, self._place_xy, [p.name for p in self._places])
        blocked = np.vstack([label_boxes(xy, labels, scale), marker_boxes(xy, scale)])
        names = [p.name if p.name not in named else "" for p in self._places]
        return labels, tuple(place_labels(self._place_xy, names, self._place_rank, scale, blocked))

    def _log_routes(self, core, force: bool) -> None:
        rr = self.rr
        orders = []
        for cart in core.carts.values():  # the carts' current orders, not every order ever given
            rec = core.orders.get(cart.order_id) if cart.order_id else None
            if rec is not None and rec.status == "active" and len(rec.waypoints) >= 2:
                orders.append(rec)
        orders.sort(key=lambda o: o.order_id)
        if not self._changed("routes", tuple((o.order_id, o.update_id) for o in orders), force):
            return
        strips = [self._pts(o.waypoints) for o in orders]
        colors = [ORDER_COLORS.get(o.kind, OTHER_ORDER) for o in orders]
        labels = [f"{o.cart_id}: {o.kind} order {o.order_id}" + (f" for {o.ride_id}" if o.ride_id else "")
                  for o in orders]
        self.rec.log("/fleet/routes", rr.LineStrips2D(strips, colors=colors, radii=_ui(1.6), labels=labels,
                                                      show_labels=False, draw_order=20.0))

    def _log_rides(self, core, force: bool) -> None:
        rr = self.rr
        rides = sorted(core.open_rides.values(), key=lambda r: r.ride_id)
        if not self._changed("rides", tuple((r.ride_id, r.state, r.cart_id) for r in rides), force):
            return
        # A pickup matters until the rider is aboard; the drop-off until the ride ends.
        waiting = [r for r in rides if r.state not in ("boarding", "to_dropoff")]
        for path, group, attr, color, what in (("/rides/pickups", waiting, "pickup_xy", PICKUP, "pickup"),
                                               ("/rides/dropoffs", rides, "dropoff_xy", DROPOFF, "drop-off")):
            labels = [f"{r.ride_id}{' (' + r.rider + ')' if r.rider else ''} {what} "
                      f"{r.pickup if what == 'pickup' else r.dropoff}, {r.state}"
                      + (f", {r.cart_id}" if r.cart_id else "") for r in group]
            pts = self._pts([getattr(r, attr) for r in group]) if group else np.zeros((0, 2))
            self.rec.log(path, rr.Points2D(pts, radii=_ui(4.5), colors=color, labels=labels, show_labels=False,
                                           draw_order=25.0))

    def _log_traffic(self, core, traffic, now: float, force: bool) -> None:
        """Reservations (the future part of every planned trajectory, and its timed holds) and near misses."""
        rr = self.rr
        table = traffic.table
        due = force or now >= self._next_traffic
        if due and self._changed("table", table.version, force):
            self._next_traffic = now + TRAFFIC_S
            t_now = traffic.fleet_time(now)
            strips, labels, holds, hold_labels = [], [], [], []
            for owner, traj in table.trajectories.items():
                if len(traj.xy) < 2:
                    continue
                ahead = traj.t_out >= t_now
                pts = traj.xy[ahead] if ahead.sum() >= 2 else traj.xy[-2:]
                strips.append(self._pts(pts))
                labels.append(f"reserved for {owner}")
                wait = (traj.t_out - traj.t_in > 1.0) & np.isfinite(traj.t_out) & ahead
                for i in np.nonzero(wait)[0]:
                    holds.append(traj.xy[i])
                    hold_labels.append(f"{owner} waits {(traj.t_out[i] - traj.t_in[i]):.0f} s "
                                       f"{where_text(self.course, *traj.xy[i])}")
            self._holds = hold_labels
            self.rec.log("/traffic/reservations", rr.LineStrips2D(strips, colors=(255, 255, 255, 140),
                                                                  radii=_ui(0.6), labels=labels, show_labels=False,
                                                                  draw_order=15.0))
            self.rec.log("/traffic/holds", rr.Points2D(self._pts(holds) if holds else np.zeros((0, 2)),
                                                       radii=_ui(3.5), colors=HOLD, labels=hold_labels,
                                                       show_labels=False, draw_order=26.0))
        total = core.counters.get("near_misses", 0)
        if total != self._near_seen or force:
            self._near_seen = total
            shown = list(core.near_misses)[-NEAR_MISSES_SHOWN:]
            self.rec.log("/traffic/near_misses", rr.Points2D(
                self._pts([(m[4], m[5]) for m in shown]) if shown else np.zeros((0, 2)), radii=_ui(4.0),
                colors=NEAR_MISS, labels=[f"near miss {m[1]}-{m[2]}: {m[3]:.1f} m apart" for m in shown],
                show_labels=False, draw_order=27.0))

    def _log_incidents(self, core, force: bool) -> None:
        rr = self.rr
        open_ = [i for i in core.incidents.values() if not i.resolved]
        spots, labels = [], []
        for inc in open_:
            cart = core.carts.get(inc.cart_id) if inc.cart_id else None
            if cart is not None and cart.xy is not None:
                spots.append(cart.xy)
                labels.append(f"INCIDENT {inc.cart_id}: {inc.kind.replace('_', ' ')}")
        if not self._changed("incidents", (tuple(labels), tuple(spots)), force):
            return
        # a ring around the cart, its text on hover: the cart's own label names the incident (see _log_carts)
        self.rec.log("/incidents", rr.Points2D(self._pts(spots) if spots else np.zeros((0, 2)), radii=_ui(12.0),
                                               colors=(255, 0, 0, 110), labels=labels, show_labels=False,
                                               draw_order=40.0))

    def _log_controls(self, core, force: bool) -> None:
        """The operators' closed areas (red outlines) and slow zones (orange), labelled with their limit."""
        rr = self.rr
        controls = getattr(core, "controls", None)
        areas = list(controls.areas.values()) if controls is not None else []
        if not self._changed("controls", tuple((a.area_id, a.kind, a.max_mps) for a in areas), force):
            return
        strips = [self._pts([*a.polygon, a.polygon[0]]) for a in areas]
        colors = [CLOSED_AREA if a.kind == "closed" else SLOW_ZONE for a in areas]
        labels = [f"{a.area_id} {'closed' if a.kind == 'closed' else f'≤ {a.max_mps:g} m/s'}"
                  + (f": {a.name}" if a.name else "") for a in areas]
        self.rec.log("/controls/areas", rr.LineStrips2D(strips, colors=colors, radii=_ui(2.0), labels=labels,
                                                        show_labels=False, draw_order=12.0))
        # The name above the area, not in its middle (where the carts and places it is about are labelled).
        tops = [self._pts([(float(np.mean([p[0] for p in a.polygon])), max(p[1] for p in a.polygon))])[0]
                for a in areas]
        self.rec.log("/controls/labels", rr.Points2D(np.array(tops).reshape(-1, 2), radii=_ui(1.0), colors=colors,
                                                     labels=labels, show_labels=True, draw_order=12.5))

    def _log_notices(self, core) -> None:
        rr = self.rr
        fresh = min(core.notice_count - self._notice_seen, len(core.notices), 50)
        self._notice_seen = core.notice_count
        if fresh <= 0:
            return
        for ts, level, text in list(core.notices)[len(core.notices) - fresh:]:
            lvl = {"info": rr.TextLogLevel.INFO, "warning": rr.TextLogLevel.WARN}.get(level, rr.TextLogLevel.ERROR)
            mark = "" if level == "info" else f"{level.upper()}: "
            self.rec.log("/log/notices", rr.TextLog(f"{_clock(ts)} {mark}{text}", level=lvl))

    def _log_metrics(self, core, now: float) -> None:
        rr, rec = self.rr, self.rec
        waiting = [r for r in core.open_rides.values() if r.cart_id is None]
        rec.log("/metrics/rides_waiting", rr.Scalars(float(len(waiting))))
        wait = float(np.mean([(now - r.queued_ts) * core.cfg.speedup for r in waiting])) if waiting else 0.0
        rec.log("/metrics/wait_s", rr.Scalars(wait))
        rec.log("/metrics/near_misses", rr.Scalars(float(core.counters.get("near_misses", 0))))
        planned = getattr(core.planner, "planned", None)
        ms = core.planner.planning_ms
        if planned is not None and planned > self._plans_seen and ms:
            fresh = ms[-min(planned - self._plans_seen, len(ms)):]
            rec.log("/metrics/planning_ms", rr.Scalars(float(max(fresh))))  # the slowest route of the second
            self._plans_seen = planned
        busy, cpu = core.metrics.get("loop_busy_s"), time.process_time()
        if busy is not None:
            if self._busy is not None and now > self._busy[0]:
                wall = now - self._busy[0]
                rec.log("/metrics/loop_busy_pct", rr.Scalars(100.0 * (busy - self._busy[1]) / wall))
                rec.log("/metrics/process_cpu_pct", rr.Scalars(100.0 * (cpu - self._busy[2]) / wall))
            self._busy = (now, busy, cpu)

    def _log_panel(self, core, traffic, now: float, force: bool) -> None:
        """The Carts table: every cart's mode, battery, where it is, its ride and rider; then the timed holds."""
        rr = self.rr
        lines = ["| cart | mode | battery | where | ride |", "|---|---|---|---|---|"]
        controls = getattr(core, "controls", None)
        for c in sorted(core.carts.values(), key=lambda c: c.cart_id):
            st = c.state
            where = where_text(self.course, *c.xy) if c.xy is not None else "-"
            ride = core.open_rides.get(c.ride_id) if c.ride_id else None
            what = "-"
            if ride is not None:
                what = f"{ride.ride_id}{' (' + ride.rider + ')' if ride.rider else ''}: {ride.pickup} → " \
                       f"{ride.dropoff}, {ride.state}"
            elif c.task:
                what = c.task
            battery = f"{st.battery:.0%}" if st else "-"
            out = "" if controls is None or controls.in_service(c.cart_id) else " (out of service)"
            lines.append(f"| {c.cart_id} | {mode_text(st.mode if st else None, c.online)}{out} | {battery} | {where} | "
                         f"{what} |")
        if controls is not None and (controls.paused or controls.recalled or controls.cart_path_only or controls.out
                                     or controls.areas):
            lines = ["**Standing orders**: " + controls.summary(), "", *lines]
        holds = self._holds
        lines += ["", f"**Timed holds** ({len(holds)})" + ("" if holds else ": none")]
        lines += [f"- {h}" for h in holds[:30]]
        if len(holds) > 30:
            lines.append(f"- … and {len(holds) - 30} more")
        text = "\n".join(lines)
        if self._changed("panel", text, force):
            self.rec.log("/panel/carts", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN))

    def close(self, timeout_s: float = CLOSE_S) -> None:
        """Flush and close the sinks, waiting at most ``timeout_s``: a viewer too slow to take the rest of the live
        stream must not keep the dispatcher from stopping (the file then lacks its last moments)."""
        done = threading.Event()

        def finish():
            try:
                self.rec.flush(timeout_sec=timeout_s)
                self.rec.disconnect()
            except Exception as exc:  # never let a viewer problem block shutdown
                log.warning("rerun: could not close the recording cleanly: %s", exc)
            finally:
                done.set()

        threading.Thread(target=finish, name="rerun-close", daemon=True).start()
        if not done.wait(timeout_s + 1.0):
            log.warning("rerun: the live view did not drain within %.0f s (a slow viewer?); stopping anyway", timeout_s)
            self.rr.unregister_shutdown()  # rerun's own exit handler would wait for it too


def _clock(ts: float) -> str:
    """Wall-clock time of day for the log (local time of the dispatcher's host)."""
    return time.strftime("%H:%M:%S", time.localtime(ts))


def _heading(cart) -> float:
    if cart.pose is not None:
        return cart.pose.heading
    return cart.state.heading if cart.state is not None else 0.0


def _same(a, b) -> bool:
    try:
        return bool(a == b)
    except ValueError:  # numpy arrays
        return np.array_equal(a, b)


def _group_labels(xy: np.ndarray, texts: list[str], radius_m: float) -> list[str]:
    """One label per group of items linked by gaps of at most ``radius_m`` (the group's label goes on its first
    item, the others get ""), its names in short (``charger-1 … charger-4``), so that places side by side do not
    pile their labels on top of each other. Empty texts take no part."""
    from scipy.sparse.csgraph import connected_components

    from planner.course import fold_names

    labels = [""] * len(texts)
    keep = np.array([i for i, t in enumerate(texts) if t], dtype=np.int64)
    if not len(keep):
        return labels
    pts = xy[keep]
    near = np.hypot(pts[:, None, 0] - pts[None, :, 0], pts[:, None, 1] - pts[None, :, 1]) <= radius_m
    _, group = connected_components(near, directed=False)  # single link: close to any member joins
    for g in np.unique(group):
        members = keep[group == g]
        labels[int(members[0])] = fold_names([texts[j] for j in members])
    return labels


def label_scale(course) -> float:
    """Course metres per UI point when the course view opens: the whole course fitted into LABEL_VIEW_PT."""
    return max(course.width_m / LABEL_VIEW_PT[0], course.height_m / LABEL_VIEW_PT[1])


def label_boxes(xy: np.ndarray, labels: list[str], scale: float) -> np.ndarray:
    """(x0, y0, x1, y1) in course metres (y up) of the text of each non-empty label as the viewer draws it, under
    its point ``xy``, at ``scale`` metres per UI point; shape (k, 4) for the k non-empty labels."""
    keep = [i for i, t in enumerate(labels) if t]
    if not keep:
        return np.zeros((0, 4))
    pts = np.asarray(xy, dtype=float).reshape(-1, 2)[keep]
    half_w = (LABEL_CHAR_PT * np.array([len(labels[i]) for i in keep]) + LABEL_PAD_PT) * scale / 2
    top = pts[:, 1] - LABEL_GAP_PT * scale
    return np.column_stack([pts[:, 0] - half_w, top - LABEL_H_PT * scale, pts[:, 0] + half_w, top])


def marker_boxes(xy: np.ndarray, scale: float) -> np.ndarray:
    """(x0, y0, x1, y1) in course metres of the carts' markers (a fixed size on screen) at ``scale``."""
    pts = np.asarray(xy, dtype=float).reshape(-1, 2)
    r = MARKER_PT * scale
    return np.column_stack([pts - r, pts + r])


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Which boxes of ``a`` overlap which of ``b``: a (len(a), len(b)) bool matrix."""
    return ((a[:, None, 0] < b[None, :, 2]) & (b[None, :, 0] < a[:, None, 2])
            & (a[:, None, 1] < b[None, :, 3]) & (b[None, :, 1] < a[:, None, 3]))


def cart_labels(xy: np.ndarray, texts: list[str], scale: float, place_xy: np.ndarray | None = None,
                place_names: list[str] = (), most: int = 3) -> tuple[list[str], set[str]]:
    """One label per group of carts (course metres ``xy``, one text each), ``""`` for the others, so that no two
    labels overlap and no label hides a cart's marker in the course view as it opens (``scale``, metres per UI
    point, see :func:`label_scale`): carts start in groups linked by gaps of at most LABEL_GROUP_M; two groups
    whose label boxes overlap, or one of whose label covers a marker of the other, become one, until none do
    (unless no cart of one is within LABEL_MERGE_M of one of the other: a label then overlaps, it does not name
    carts far from where it is).
    A group's label goes on its cart nearest the group's centre and names its carts one after the other (at most
    ``most``, then "N more"), then the named place all of them are within NEAR_PLACE_M of, if any: ``cart-01
    idle, cart-02 charging · at charger-2`` (one line: the viewer cuts a label after its first line). Returns the
    labels and the names of the places they name."""
    from scipy.sparse.csgraph import connected_components

    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    n = len(texts)
    labels = [""] * n
    if not n:
        return labels, set()
    has_places = place_xy is not None and len(place_xy) > 0
    d_place = (np.hypot(xy[:, None, 0] - place_xy[None, :, 0], xy[:, None, 1] - place_xy[None, :, 1])
               if has_places else None)
    gaps = np.hypot(xy[:, None, 0] - xy[None, :, 0], xy[:, None, 1] - xy[None, :, 1])
    _, group = connected_components(gaps <= LABEL_GROUP_M, directed=False)
    markers = marker_boxes(xy, scale)
    while True:
        groups = [np.nonzero(group == g)[0] for g in np.unique(group)]
        anchors, texts_g, named = [], [], set()
        for members in groups:
            centre = xy[members].mean(axis=0)
            anchor = int(members[np.argmin(np.hypot(*(xy[members] - centre).T))])
            names = [texts[j] for j in members]
            text = ", ".join(names if len(names) <= most else [*names[:most - 1], f"{len(names) - most + 1} more"])
            if has_places:
                j = int(np.argmin(d_place[anchor]))
                if d_place[members, j].max() <= NEAR_PLACE_M:
                    text += f" · {'at' if d_place[anchor, j] <= AT_PLACE_M else 'near'} {place_names[j]}"
                    named.add(place_names[j])
            anchors.append(anchor)
            texts_g.append(text)
        boxes = label_boxes(xy[anchors], texts_g, scale)
        member_of = np.zeros((len(groups), n), dtype=np.int64)
        for gi, members in enumerate(groups):
            member_of[gi, members] = 1
        # label over label, or a label over a marker of another group's cart; groups far apart stay apart
        touch = _overlap(boxes, boxes) | ((_overlap(boxes, markers).astype(np.int64) @ member_of.T) > 0)
        near_rows = np.stack([gaps[members].min(axis=0) for members in groups])  # group x cart
        touch &= np.stack([near_rows[:, members].min(axis=1) for members in groups], axis=1) <= LABEL_MERGE_M
        np.fill_diagonal(touch, False)
        if not touch.any():
            break
        _, merged = connected_components(touch | touch.T, directed=False)
        group = merged[group_of(groups, n)]
    for anchor, text in zip(anchors, texts_g, strict=True):
        labels[anchor] = text
    return labels, named


def group_of(groups: list[np.ndarray], n: int) -> np.ndarray:
    """For each of ``n`` items, the index of the group in ``groups`` holding it."""
    out = np.empty(n, dtype=np.int64)
    for gi, members in enumerate(groups):
        out[members] = gi
    return out


def place_labels(place_xy: np.ndarray, names: list[str], rank: list[int], scale: float,
                 blocked: np.ndarray) -> list[str]:
    """The places' labels: places within PLACE_GROUP_M of each other share one (``charger-1 … charger-4``);
    a label is left out ("") where its box would overlap one of ``blocked`` (the carts' labels and markers,
    course metres, see :func:`label_boxes`) or a place's label kept before it, places of a lower ``rank`` first
    (see PLACE_ORDER). ``""`` names (a place a cart's label names) take no part."""
    labels = _group_labels(place_xy, names, PLACE_GROUP_M)
    order = sorted((i for i, t in enumerate(labels) if t), key=lambda i: (rank[i], i))
    kept = [b for b in np.asarray(blocked, dtype=float).reshape(-1, 4)]
    for i in order:
        box = label_boxes(place_xy[i:i + 1], [labels[i]], scale)
        if kept and _overlap(box, np.array(kept)).any():
            labels[i] = ""
        else:
            kept.append(box[0])
    return labels


def check_grpc_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` for ``--rerun-grpc``: a loopback address (reach it from elsewhere through an SSH tunnel) and
    a port nothing listens on yet. Raises ValueError saying what to use."""
    import ipaddress
    import socket

    host, sep, port = text.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--rerun-grpc {text!r}: use HOST:PORT, e.g. 127.0.0.1:9876")
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise ValueError(f"--rerun-grpc {text!r}: the live view serves the whole fleet to anyone who connects, so it "
                         "binds only to this machine: use 127.0.0.1:PORT and reach it from elsewhere through an SSH "
                         "tunnel (ssh -L PORT:127.0.0.1:PORT this-host)")
    host = "127.0.0.1" if host == "localhost" else host
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as rerun's server binds: TIME_WAIT is no conflict
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            raise ValueError(f"--rerun-grpc {text!r}: port {port} on {host} is already in use ({exc.strerror}): "
                             "another dispatcher or a rerun viewer has it; pick another port") from None
    return host, int(port)

