"""``fleet-course``: make a course map from OpenStreetMap, check it, and look at it.

    fleet-course import-osm FILE.osm --out DIR [--resolution 1.0] [--course-name NAME] [--place NAME=LAT,LON ...]
    fleet-course check DIR|NAME|FILE.toml
    fleet-course render DIR|NAME|FILE.toml --out FILE.png [--routes A:B ...] [--check] [--area X0,Y0,X1,Y1]

A course is named by a built-in name (``crescent-hill``), a course TOML, or a directory holding one course TOML
(what ``import-osm --out DIR`` writes). Exit status: 0 done (``check``: no problems), 1 ``check`` found problems,
2 bad input (the message says what to do). No network: the planner library, Pillow and files only.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import numpy as np

from planner import CourseError, PlanningError, load_course, save_course
from planner.check import check_course
from planner.osm import import_osm, load_places_arg
from planner.render import render_course, window

from .errors import RouteError

log = logging.getLogger("fleet-course")


class UsageError(Exception):
    """Bad input on the command line; the message says what to use instead."""


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-course", description="Make, check and look at course maps.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    imp = sub.add_parser("import-osm", help="a course (PNG + TOML) from an OpenStreetMap XML extract",
                         description="Import a golf course from an OSM XML file (see docs/courses.md).")
    imp.add_argument("osm", metavar="FILE.osm", help="OSM XML 0.6 (openstreetmap.org export or Overpass)")
    imp.add_argument("--out", required=True, metavar="DIR", help="directory to write NAME.toml, NAME.png, "
                     "NAME.attribution.txt and NAME.import-report.txt into (created if missing)")
    imp.add_argument("--resolution", type=float, default=1.0, metavar="M", help="metres per cell (default 1.0)")
    imp.add_argument("--course-name", metavar="NAME", help="course name (default: from the course's name tag)")
    imp.add_argument("--outside", default="out_of_bounds", metavar="CLASS", help="terrain class outside the "
                     "course boundary (default out_of_bounds; 'keep' draws the data there too)")
    imp.add_argument("--path-width", type=float, default=3.0, metavar="M", help="width of cart paths without a "
                     "width tag (default 3.0 m)")
    imp.add_argument("--road-width", type=float, default=4.0, metavar="M", help="width of service roads without "
                     "a width tag (default 4.0 m)")
    imp.add_argument("--chargers", type=int, default=4, metavar="N", help="chargers to place beside the clubhouse "
                     "when the data maps none (default 4; 0 for none)")
    imp.add_argument("--place", action="append", default=[], metavar="NAME=LAT,LON", help="add or correct a place "
                     "(WGS84 degrees), e.g. --place clubhouse=38.2610,-85.6833 (repeatable)")
    imp.add_argument("--force", action="store_true", help="overwrite a course of that name in DIR")
    chk = sub.add_parser("check", help="what to fix before carts drive on a course",
                         description="Check a course: drivable area, connected areas, unreachable places, narrow "
                         "passages, chargers, pull-off spots.")
    chk.add_argument("course", metavar="DIR|NAME|FILE.toml")
    rnd = sub.add_parser("render", help="a picture of a course with its places and routes",
                         description="Render a course to a PNG, optionally with routes between places.")
    rnd.add_argument("course", metavar="DIR|NAME|FILE.toml")
    rnd.add_argument("--out", required=True, metavar="FILE.png")
    rnd.add_argument("--routes", nargs="*", default=[], metavar="A:B", help="routes to draw, e.g. clubhouse:tee-5 "
                     "green-2:tee-3 (planned as the dispatcher plans them)")
    rnd.add_argument("--scale", type=int, metavar="PX", help="pixels per cell (default: about 2400 px across)")
    rnd.add_argument("--no-labels", action="store_true", help="draw place markers without their names")
    rnd.add_argument("--check", action="store_true", help="ring what `fleet-course check` finds (narrow passages, "
                     "unreachable places and their nearest gap) in red")
    rnd.add_argument("--area", metavar="X0,Y0,X1,Y1", help="draw only this part (course metres), e.g. a detail")
    return p


def resolve(spec: str) -> Path | str:
    """DIR (holding one course TOML) | built-in NAME | FILE.toml -> what load_course takes."""
    path = Path(spec)
    if path.is_dir():
        tomls = sorted(path.glob("*.toml"))
        if not tomls:
            raise UsageError(f"{spec} holds no course TOML; make one with `fleet-course import-osm FILE.osm --out "
                             f"{spec}`")
        if len(tomls) > 1:
            raise UsageError(f"{spec} holds several courses ({', '.join(t.name for t in tomls)}): name the TOML")
        return tomls[0]
    return spec


def cmd_import(args) -> int:
    places = load_places_arg(args.place)
    result = import_osm(args.osm, resolution_m=args.resolution, course_name=args.course_name, outside=args.outside,
                        path_width_m=args.path_width, road_width_m=args.road_width, chargers=args.chargers,
                        places=places)
    course = result.course
    out = Path(args.out)
    toml = out / f"{course.name}.toml"
    if toml.exists() and not args.force:
        raise UsageError(f"{toml} exists: pass --force to overwrite it, or another --out or --course-name")
    try:
        out.mkdir(parents=True, exist_ok=True)
        save_course(course, toml)
        report = out / f"{course.name}.import-report.txt"
        report.write_text(result.report.text() + "\n", encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write to {out}: {exc.strerror or exc}") from None
    print(result.report.text())
    print()
    print(f"wrote {toml} and {toml.with_suffix('.png').name} ({course.cols} x {course.rows} cells at "
          f"{course.resolution_m:g} m, {len(course.places)} places), {report.name}, "
          f"{toml.stem}.attribution.txt (the data's licence: ship it with the map)")
    checked = check_course(load_course(toml))
    print(checked.text())
    print(f"next: look at it with `fleet-course render {out} --out {course.name}.png`")
    return 0


def cmd_check(args) -> int:
    course = load_course(resolve(args.course))
    report = check_course(course)
    _pull_off_check(course, report)
    print(report.text())
    return 1 if report.problems else 0


def _pull_off_check(course, report) -> None:
    """Where carts pull off the path after a drop-off (the dispatcher's own rule, dispatcher.traffic.PullOffs)."""
    from .core import Config, Dispatcher
    from .routes import RoutePlanner

    core = Dispatcher(Config(settle_s=0.0), RoutePlanner(course), now=0.0)
    pull = core.traffic.pull_offs
    grid = core.grid
    stops = [p.name for p in course.places.values() if p.kind in ("tee", "green", "clubhouse", "parking", "place")]
    none = [n for n in stops if pull.near(grid.cell_of(n)) is None]
    if none:
        report.add("warning", "pull-offs", f"no spot to pull off the path within {pull.search_cells * course.resolution_m:.0f} m of "
                   f"{', '.join(none)}: a cart that drops a rider there stays on the path until its next order")
    else:
        report.add("ok", "pull-offs", f"every one of the {len(stops)} stops has a spot to pull off the path nearby")


def cmd_render(args) -> int:
    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise UsageError(f"--out {args.out}: use a .png file name")
    course = load_course(resolve(args.course))
    if args.scale is not None and not 1 <= args.scale <= 16:
        raise UsageError("--scale: use 1 to 16 pixels per cell")
    routes = []
    if args.routes:
        from .routes import RoutePlanner

        planner = RoutePlanner(course)
        grid = planner.grid
        for spec in args.routes:
            a, sep, b = spec.partition(":")
            if not sep or not a or not b:
                raise UsageError(f"--routes {spec!r}: use FROM:TO with place names, e.g. clubhouse:tee-5")
            try:
                route = planner.plan(grid.cell_of(a), grid.cell_of(b))
            except RouteError as exc:
                raise UsageError(f"no route {a} -> {b}: {exc}") from None
            routes.append((f"{a} -> {b}", route.waypoints))
    marks = []
    if args.check:
        found = check_course(course)
        marks += [(*n.xy, f"narrow: {n.free_width_m:.1f} m") for n in found.narrow]
        for gap in found.unreachable.values():
            marks.append((*gap.near, f"{gap.place} cut off: {gap.width_m:.1f} m gap"))
    if args.area:
        try:
            x0, y0, x1, y1 = (float(v) for v in args.area.split(","))
            course, (dx, dy) = window(course, x0, y0, x1, y1)
        except ValueError as exc:
            raise UsageError(f"--area {args.area}: {exc if 'window' in str(exc) else 'use X0,Y0,X1,Y1 in course metres'}"
                             ) from None
        routes = [(label, wp - np.array([dx, dy])) for label, wp in routes]
        marks = [(x - dx, y - dy, text) for x, y, text in marks]
    image = render_course(course, routes, scale=args.scale, labels=not args.no_labels, marks=marks)
    try:
        image.save(out)
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror or exc}") from None
    print(f"wrote {out} ({image.width} x {image.height} px, {len(routes)} route(s))")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    try:
        return {"import-osm": cmd_import, "check": cmd_check, "render": cmd_render}[args.command](args)
    except (UsageError, CourseError, PlanningError) as exc:
        print(f"fleet-course {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fleet-course {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the output was piped into a reader that stopped early (| head): not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
