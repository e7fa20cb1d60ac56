"""What an operator needs to know about a course map before carts drive on it.

    report = check_course(load_course("crescent-hill"))
    print(report.text()); sys.exit(1 if report.problems else 0)

Measured on the planning grid the dispatcher uses (footprint-inflated, :mod:`planner.footprint`): drivable area,
connected components, places that cannot be reached from the clubhouse (with the nearest gap: where, how wide, and
what is in it), narrow passages where the drivable network is too tight for the cart's width plus margin, and the
chargers. Positions are course metres (x east, y north) and WGS84. Pure: numpy and scipy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

DRIVE_MAX_COST = 1.25  # terrain this cheap is the drivable network (cart path, bridge, parking, charger)
SNAP_OK_M = 3.0  # a place drawn this close to room for the cart (inside the footprint band) is fine


@dataclass(frozen=True)
class Finding:
    """One line of the check: ``level`` ok, warning or problem (a problem must be fixed before carts drive)."""

    level: str
    topic: str
    text: str


@dataclass(frozen=True)
class Gap:
    """Why a place cannot be reached: the nearest gap between its area and the clubhouse's network.

    ``near``/``far``: course metres of the gap's ends on the place's side and on the network's side;
    ``width_m``: their distance; ``blocked_by``: what lies between (terrain classes, or ``room for the cart``
    where the ground is passable but narrower than the cart's width plus margin)."""

    place: str
    area_m2: float
    snapped_m: float
    near: tuple[float, float]
    far: tuple[float, float]
    width_m: float
    blocked_by: tuple[str, ...]


@dataclass(frozen=True)
class Narrow:
    """A stretch of the drivable network without room for the cart: centre in course metres, its size, the room
    there (``free_width_m``) against what the cart needs, and whether carts can get round it off the network."""

    xy: tuple[float, float]
    cells: int
    free_width_m: float
    need_m: float
    passable_around: bool


@dataclass
class CheckReport:
    course: str
    findings: list[Finding] = field(default_factory=list)
    drivable_m2: float = 0.0  # passable for the cart's centre (after the footprint)
    network_m2: float = 0.0  # cart path, bridges, parking, chargers
    components: int = 0
    reference: str = ""  # the place reachability is measured from
    unreachable: dict[str, Gap] = field(default_factory=dict)
    narrow: list[Narrow] = field(default_factory=list)
    chargers: list[str] = field(default_factory=list)

    def add(self, level: str, topic: str, text: str) -> None:
        self.findings.append(Finding(level, topic, text))

    @property
    def problems(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "problem"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "warning"]

    def text(self) -> str:
        mark = {"ok": "ok     ", "warning": "WARNING", "problem": "PROBLEM"}
        out = [f"check of course {self.course}"]
        out += [f"  {mark[f.level]} {f.topic}: {f.text}" for f in self.findings]
        verdict = (f"{len(self.problems)} problem(s) to fix before carts drive" if self.problems
                   else "no problems" + (f" ({len(self.warnings)} warning(s))" if self.warnings else ""))
        out.append(verdict)
        return "\n".join(out)


def _xy(course, cell) -> tuple[float, float]:
    x, y = course.cell_to_xy(*cell)
    return (round(x, 1), round(y, 1))


def _where(course, cell) -> str:
    x, y = course.cell_to_xy(*cell)
    lat, lon = course.cell_to_latlon(*cell)
    return f"({x:.0f}, {y:.0f}) m = {lat:.6f}, {lon:.6f}"


def check_course(course, half_width_m: float | None = None, margin_m: float | None = None) -> CheckReport:
    """Check ``course`` for a cart of ``half_width_m`` plus ``margin_m`` (defaults: planner.footprint's)."""
    pg = course.planning_grid(half_width_m, margin_m)
    rep = CheckReport(course.name)
    res = course.resolution_m
    cell_m2 = res * res
    raw_ok = np.isfinite(course.cost)
    labels = pg.grid.components
    passable = labels > 0
    cheap = raw_ok & (course.cost <= DRIVE_MAX_COST)
    need = 2 * pg.clearance_m
    rep.drivable_m2 = float(passable.sum() * cell_m2)
    rep.network_m2 = float(cheap.sum() * cell_m2)
    rep.components = int(labels.max())
    rep.add("ok", "area", f"{course.width_m:.0f} x {course.height_m:.0f} m at {res:g} m per cell; passable ground "
            f"{raw_ok.sum() * cell_m2:,.0f} m², of it {rep.drivable_m2:,.0f} m² with room for the cart "
            f"({need:.1f} m: half-width {pg.half_width_m} m + margin {pg.margin_m} m each side); drivable network "
            f"(cart path, bridge, parking, charger) {rep.network_m2:,.0f} m²")
    # The reference: the clubhouse's network (else the largest).
    if "clubhouse" in course.places:
        rep.reference = "clubhouse"
        ref = int(labels[pg.place_cells["clubhouse"]])
    else:
        rep.reference = "the largest drivable area"
        ref = pg.main_component
        rep.add("warning", "places", "no place called 'clubhouse': reachability is measured from the largest "
                "drivable area (name the place carts start from 'clubhouse')")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    others = [(int(sizes[i]), i) for i in range(1, len(sizes)) if i != ref and sizes[i] > 0]
    others.sort(reverse=True)
    text = (f"{rep.components} connected area(s); the {rep.reference}'s covers {sizes[ref] * cell_m2:,.0f} m² "
            f"({sizes[ref] / max(passable.sum(), 1):.0%} of the drivable ground)")
    if others:
        biggest = ", ".join(f"{n * cell_m2:,.0f} m² at {_where(course, _centre(labels == i))}" for n, i in others[:3])
        text += f"; cut off from it: {len(others)} area(s), the largest {biggest}"
    rep.add("ok" if not others or others[0][0] * cell_m2 < 500 else "warning", "components", text)
    _check_places(course, pg, rep, labels, ref, raw_ok)
    _check_narrow(course, rep, labels, ref, raw_ok, cheap, need)
    rep.chargers = sorted(p.name for p in course.places_of_kind("charger"))
    if not rep.chargers:
        rep.add("problem", "chargers", "no place of kind 'charger': the dispatcher never sends a cart to charge and "
                "batteries run flat; add [places.charger-1] with x, y and kind = \"charger\" (fleet-course "
                "import-osm places chargers beside the clubhouse unless --chargers 0)")
    else:
        bad = [c for c in rep.chargers if c in rep.unreachable]
        rep.add("problem" if bad else "ok", "chargers", f"{len(rep.chargers)} charger(s): {', '.join(rep.chargers)}"
                + (f"; unreachable: {', '.join(bad)}" if bad else ", all reachable"))
    return rep


def _centre(mask: np.ndarray) -> tuple[int, int]:
    rr, cc = np.nonzero(mask)
    k = int(np.argmin(np.hypot(rr - rr.mean(), cc - cc.mean())))
    return int(rr[k]), int(cc[k])


def _check_places(course, pg, rep: CheckReport, labels, ref: int, raw_ok) -> None:
    res = course.resolution_m
    to_ref = None
    raw_labels = None
    fine = []
    for name, place in course.places.items():
        drawn = place.cell
        lab = int(labels[drawn])
        planned = pg.place_cells[name]
        snapped = math.hypot(planned[0] - drawn[0], planned[1] - drawn[1]) * res
        if lab == ref or (lab == 0 and snapped <= SNAP_OK_M and labels[planned] == ref):
            fine.append(name)
            continue
        if to_ref is None:
            _d, to_ref = ndimage.distance_transform_edt(labels != ref, sampling=res, return_indices=True)
        if lab > 0:
            region = labels == lab
        else:  # drawn where the cart has no room: the passable ground around it
            if raw_labels is None:
                raw_labels, _ = ndimage.label(raw_ok)
            region = raw_labels == raw_labels[drawn]
        rr, cc = np.nonzero(region)
        far_r, far_c = to_ref[0, rr, cc], to_ref[1, rr, cc]
        dist = np.hypot(rr - far_r, cc - far_c) * res
        k = int(np.argmin(dist))
        near, far = (int(rr[k]), int(cc[k])), (int(far_r[k]), int(far_c[k]))
        gap = Gap(name, float(region.sum() * res * res), snapped, _xy(course, near), _xy(course, far),
                  float(dist[k]), _between(course, labels, near, far))
        rep.unreachable[name] = gap
        rep.add("problem", "places", f"{name} cannot be reached from the {rep.reference}: it is in an area of "
                f"{gap.area_m2:,.0f} m² cut off from the network (the dispatcher would stop {snapped:.0f} m away, at "
                f"{_where(course, planned)}); nearest gap {gap.width_m:.1f} m wide from {_where(course, near)} to "
                f"{_where(course, far)}, across {', '.join(gap.blocked_by) or 'nothing'}")
    if fine:
        rep.add("ok", "places", f"{len(fine)} of {len(course.places)} places reachable from the {rep.reference}")


def _between(course, labels, a, b) -> tuple[str, ...]:
    """What lies on the straight line between cells a and b where the cart has no room."""
    n = max(2, int(math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) * 2)) + 1)
    rr = np.rint(np.linspace(a[0], b[0], n)).astype(int)
    cc = np.rint(np.linspace(a[1], b[1], n)).astype(int)
    names = {t.id: t.name for t in course.terrains}
    out: list[str] = []
    for r, c in zip(rr, cc, strict=True):
        if labels[r, c] > 0:
            continue
        what = names[int(course.terrain[r, c])] if not np.isfinite(course.cost[r, c]) else "room for the cart"
        if what not in out:
            out.append(what)
    return tuple(sorted(out, key=lambda w: w == "room for the cart"))  # the obstacles first


def _check_narrow(course, rep: CheckReport, labels, ref: int, raw_ok, cheap, need: float) -> None:
    """Network cells without room for the cart that cut the network in two (not the mere edges of a path)."""
    res = course.resolution_m
    blocked = cheap & (labels == 0)
    if not blocked.any():
        rep.add("ok", "narrow passages", f"the drivable network has room for the cart ({need:.1f} m) everywhere")
        return
    net_labels, _ = ndimage.label(cheap & (labels > 0))
    clusters, _count = ndimage.label(blocked, structure=np.ones((3, 3)))
    clearance = ndimage.distance_transform_edt(raw_ok, sampling=res) - 0.5 * math.sqrt(2) * res
    objects = ndimage.find_objects(clusters)
    for i, sl in enumerate(objects, start=1):
        grow = tuple(slice(max(s.start - 2, 0), s.stop + 2) for s in sl)
        mine = ndimage.binary_dilation(clusters[grow] == i, structure=np.ones((3, 3)), iterations=2)
        sides = set(np.unique(net_labels[grow][mine]).tolist()) - {0}
        if len(sides) < 2:
            continue
        parts = set(np.unique(labels[grow][mine]).tolist()) - {0}
        rr, cc = np.nonzero(clusters[grow] == i)
        rr, cc = rr + grow[0].start, cc + grow[1].start
        k = int(np.argmin(np.hypot(rr - rr.mean(), cc - cc.mean())))
        centre = (int(rr[k]), int(cc[k]))
        room = max(0.0, 2 * float(clearance[rr, cc].max()))
        rep.narrow.append(Narrow(_xy(course, centre), int(len(rr)), room, need, len(parts) <= 1))
    for nar in rep.narrow:
        cell = course.xy_to_cell(*nar.xy)
        how = ("carts leave the path to get round it" if nar.passable_around
               else "carts cannot pass: the network is cut here (places beyond it are listed above if any)")
        rep.add("warning", "narrow passages",
                f"at {_where(course, cell)}: about {nar.free_width_m:.1f} m of room where the cart needs {need:.1f} m "
                f"({nar.cells} cells); {how}; widen the path (width=*) or move what hems it in")
    if not rep.narrow:
        rep.add("ok", "narrow passages", f"the drivable network has room for the cart ({need:.1f} m) along its whole "
                "length (only its edges are too close to obstacles)")
