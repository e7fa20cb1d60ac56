"""The fleet on rerun: the course map once, then one batch per tick.

Entities (2-D, in map pixel coordinates: x = course x / resolution, y = rows - course y / resolution, so the map
image and everything on it share one view):
- ``/map``: SegmentationImage of terrain ids with an AnnotationContext naming each terrain (static);
- ``/fleet/carts``: each cart as an oriented box (closed line strip) coloured by mode, labelled with its id;
- ``/fleet/heading``: arrows; ``/fleet/routes``: the remaining route of every active order (logged on change);
- ``/rides/pickups`` and ``/rides/dropoffs``: where waiting and active rides start and end;
- ``/incidents``: positions of open incidents; ``/events``: ride events and operator notices (TextLog);
- ``/metrics/*``: rides waiting, mean wait, planning time (Scalars).
Timelines: ``wall`` (timestamp) and ``tick`` (sequence). rerun is imported only when a sink is asked for, so
a dispatcher without ``--rrd``/``--rerun-grpc`` never loads it.
"""

from __future__ import annotations

import logging
import uuid

import numpy as np

log = logging.getLogger(__name__)

MODE_COLORS = {
    "idle": (170, 170, 170), "driving": (40, 110, 255), "waiting": (160, 60, 220), "dwelling": (255, 150, 30),
    "charging": (255, 220, 0), "fault": (230, 20, 20), None: (90, 90, 90),
}
OFFLINE = (60, 60, 60)
CART_HALF = np.array([1.2, 0.6])  # metres: half length, half width


class FleetViz:
    """Logs the dispatcher's view to an .rrd file and/or a gRPC server bound to 127.0.0.1."""

    def __init__(self, course, rrd_path: str | None = None, grpc: str | None = None):
        import rerun as rr

        self.rr = rr
        self.course = course
        self.res = course.resolution_m
        self.rec = rr.RecordingStream("fairway", recording_id=uuid.uuid4())
        sinks = []
        if rrd_path:
            sinks.append(rr.FileSink(str(rrd_path)))
        self.grpc_uri = None
        if grpc:
            host, _, port = grpc.rpartition(":")
            sink = rr.GrpcServerSink(bind_ip=host or "127.0.0.1", port=int(port))
            self.grpc_uri = sink.uri
            sinks.append(sink)
        if not sinks:
            raise ValueError("FleetViz needs an rrd path or a gRPC address")
        self.rec.set_sinks(*sinks)
        self.tick = 0
        self._routes_key = None
        self._table_version = -1
        self._near_seen = 0
        self._notice_seen = 0
        classes = [(t.id, t.name, t.color) for t in course.terrains]
        self.rec.log("/map", rr.AnnotationContext(classes), rr.SegmentationImage(course.terrain), static=True)
        if self.grpc_uri:
            log.info("rerun: live viewer with `rerun %s`", self.grpc_uri)

    def px(self, x, y):
        """Course metres -> map pixel coordinates."""
        return np.asarray(x) / self.res, self.course.rows - np.asarray(y) / self.res

    def event(self, event, now: float) -> None:
        rr = self.rr
        self.rec.set_time("wall", timestamp=now)
        text = f"{event.ride_id}: {event.state}" + (f" ({event.cart_id})" if event.cart_id else "") + \
            (f" - {event.reason}" if event.reason else "")
        level = rr.TextLogLevel.WARN if event.state in ("stranded", "failed") else rr.TextLogLevel.INFO
        self.rec.log("/events", rr.TextLog(text, level=level))

    def log_tick(self, core, now: float) -> None:
        rr = self.rr
        rec = self.rec
        self.tick += 1
        rec.set_time("tick", sequence=self.tick)
        rec.set_time("wall", timestamp=now)
        carts = [c for c in core.carts.values() if c.xy is not None]
        if carts:
            xy = np.array([c.xy for c in carts], dtype=float)
            heading = np.array([(c.pose.heading if c.pose else c.state.heading if c.state else 0.0) for c in carts])
            cx, cy = self.px(xy[:, 0], xy[:, 1])
            centres = np.column_stack([cx, cy])
            yaw = -heading  # image y points down
            corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=float)
            local = corners[None] * (CART_HALF / self.res)[None, None, :]
            c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
            boxes = np.stack([local[..., 0] * c - local[..., 1] * s, local[..., 0] * s + local[..., 1] * c], -1)
            boxes += centres[:, None, :]
            colors = [MODE_COLORS.get(c.state.mode if c.state else None, OFFLINE) if c.online else OFFLINE
                      for c in carts]
            labels = [f"{c.cart_id} {c.state.mode if c.state else ''} {c.state.battery:.0%}" if c.state else c.cart_id
                      for c in carts]
            rec.log("/fleet/carts", rr.LineStrips2D(boxes, colors=colors, radii=0.4, labels=labels, show_labels=True,
                                                    draw_order=30.0))
            vec = np.column_stack([np.cos(yaw), np.sin(yaw)]) * (3.0 / self.res)
            rec.log("/fleet/heading", rr.Arrows2D(origins=centres, vectors=vec, colors=colors, radii=0.3,
                                                  draw_order=31.0))
        active = [(o.order_id, o.update_id) for o in core.orders.values() if o.status == "active"]
        key = tuple(sorted(active))
        if key != self._routes_key:
            self._routes_key = key
            strips, colors, labels = [], [], []
            for o in core.orders.values():
                if o.status != "active" or len(o.waypoints) < 2:
                    continue
                pts = np.asarray(o.waypoints, dtype=float)
                px, py = self.px(pts[:, 0], pts[:, 1])
                strips.append(np.column_stack([px, py]))
                colors.append((255, 140, 0) if o.kind == "charge" else (30, 200, 255))
                labels.append(o.order_id)
            rec.log("/fleet/routes", rr.LineStrips2D(strips, colors=colors, radii=0.5, labels=labels,
                                                     show_labels=False, draw_order=20.0))
        traffic = getattr(core, "traffic", None)
        if traffic is not None:
            self._log_traffic(core, traffic, now)
        open_rides = [r for r in core.rides.values() if r.open]
        for name, attr, color in (("/rides/pickups", "pickup_xy", (0, 200, 80)),
                                  ("/rides/dropoffs", "dropoff_xy", (220, 40, 160))):
            if open_rides:
                pts = np.array([getattr(r, attr) for r in open_rides], dtype=float)
                px, py = self.px(pts[:, 0], pts[:, 1])
                rec.log(name, rr.Points2D(np.column_stack([px, py]), radii=2.5, colors=color,
                                          labels=[r.ride_id for r in open_rides], draw_order=25.0))
            else:
                rec.log(name, rr.Clear(recursive=False))
        stranded = [core.carts[i.cart_id].xy for i in core.incidents.values()
                    if not i.resolved and i.cart_id in core.carts and core.carts[i.cart_id].xy is not None]
        if stranded:
            pts = np.array(stranded, dtype=float)
            px, py = self.px(pts[:, 0], pts[:, 1])
            rec.log("/incidents", rr.Points2D(np.column_stack([px, py]), radii=6.0, colors=(255, 0, 0),
                                              labels=["incident"] * len(stranded), draw_order=40.0))
        waiting = [r for r in open_rides if r.cart_id is None]
        rec.log("/metrics/rides_waiting", rr.Scalars(float(len(waiting))))
        if waiting:
            rec.log("/metrics/wait_s", rr.Scalars(float(np.mean([(now - r.queued_ts) * core.cfg.speedup
                                                                  for r in waiting]))))
        if core.planner.planning_ms:
            rec.log("/metrics/planning_ms", rr.Scalars(float(core.planner.planning_ms[-1])))
        fresh = min(core.notice_count - self._notice_seen, len(core.notices), 50)
        self._notice_seen = core.notice_count
        for _ts, level, text in list(core.notices)[len(core.notices) - fresh:] if fresh > 0 else []:
            lvl = {"info": rr.TextLogLevel.INFO, "warning": rr.TextLogLevel.WARN}.get(level, rr.TextLogLevel.ERROR)
            rec.log("/events", rr.TextLog(text, level=lvl))

    def _log_traffic(self, core, traffic, now: float) -> None:
        """Reservations (the future part of every planned trajectory, and its timed holds) and near misses."""
        rr = self.rr
        table = traffic.table
        if table.version != self._table_version:
            self._table_version = table.version
            t_now = traffic.fleet_time(now)
            strips, labels, holds, hold_labels = [], [], [], []
            for owner, traj in table.trajectories.items():
                if len(traj.xy) < 2:
                    continue
                ahead = traj.t_out >= t_now
                pts = traj.xy[ahead] if ahead.sum() >= 2 else traj.xy[-2:]
                px, py = self.px(pts[:, 0], pts[:, 1])
                strips.append(np.column_stack([px, py]))
                labels.append(owner)
                wait = (traj.t_out - traj.t_in > 1.0) & np.isfinite(traj.t_out) & ahead
                for i in np.nonzero(wait)[0]:
                    hx, hy = self.px(traj.xy[i, 0], traj.xy[i, 1])
                    holds.append((float(hx), float(hy)))
                    hold_labels.append(f"{owner} waits {traj.t_out[i] - traj.t_in[i]:.0f} s")
            self.rec.log("/traffic/reservations", rr.LineStrips2D(strips, colors=(120, 255, 120), radii=0.3,
                                                                  labels=labels, show_labels=False, draw_order=15.0))
            if holds:
                self.rec.log("/traffic/holds", rr.Points2D(holds, radii=1.5, colors=(255, 255, 255),
                                                          labels=hold_labels, draw_order=26.0))
            else:
                self.rec.log("/traffic/holds", rr.Clear(recursive=False))
        total = core.counters.get("near_misses", 0)
        if total > self._near_seen:
            new = list(core.near_misses)[-(total - self._near_seen):]
            pts = [self.px(m[4], m[5]) for m in new]
            self.rec.log("/traffic/near_misses", rr.Points2D([(float(x), float(y)) for x, y in pts], radii=4.0,
                                                            colors=(255, 40, 40),
                                                            labels=[f"{m[1]}-{m[2]} {m[3]:.1f} m" for m in new]))
            self.rec.log("/metrics/near_misses", rr.Scalars(float(total)))
        self._near_seen = total

    def close(self) -> None:
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as exc:  # never let a viewer problem block shutdown
            log.warning("rerun: could not close the recording cleanly: %s", exc)
