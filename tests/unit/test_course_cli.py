"""fleet-course through its command line: import-osm, check, render, and the mistakes a newcomer makes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dispatcher.course_cli import main
from planner import load_course
from planner.render import ROUTE_COLOURS

from .test_osm import course_doc


@pytest.fixture
def osm_file(tmp_path):
    d = course_doc()
    d.way([(10, 60), (10, 5)], highway="service")
    path = tmp_path / "links.osm"
    path.write_bytes(d.xml())
    return path


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return rc, out, err


def test_import_check_render(osm_file, tmp_path, capsys):
    out_dir = tmp_path / "course"
    rc, out, _ = run(capsys, "import-osm", str(osm_file), "--out", str(out_dir), "--course-name", "links")
    assert rc == 0
    assert "places" in out and "check of course links" in out and "fleet-course render" in out
    for name in ("links.toml", "links.png", "links.attribution.txt", "links.import-report.txt"):
        assert (out_dir / name).exists(), name
    course = load_course(out_dir / "links.toml")
    assert {"tee-1", "green-1", "clubhouse"} <= set(course.places)
    rc, out, _ = run(capsys, "check", str(out_dir))
    assert rc == 0 and "pull-offs" in out and "no problems" in out
    png = tmp_path / "links-routes.png"
    rc, out, _ = run(capsys, "render", str(out_dir), "--out", str(png), "--routes", "clubhouse:tee-1", "tee-1:green-1")
    assert rc == 0 and "2 route(s)" in out
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape[1] >= course.cols  # at least a pixel per cell, plus the legend below
    for colour in ROUTE_COLOURS[:2]:
        rgb = tuple(int(colour[i : i + 2], 16) for i in (1, 3, 5))
        assert np.all(img == rgb, axis=-1).sum() > 50, colour  # both routes are drawn
    # A second import into the same place is refused unless asked for.
    rc, _, err = run(capsys, "import-osm", str(osm_file), "--out", str(out_dir), "--course-name", "links")
    assert rc == 2 and "--force" in err
    rc, _, _ = run(capsys, "import-osm", str(osm_file), "--out", str(out_dir), "--course-name", "links", "--force",
                   "--resolution", "0.5", "--place", "parking=47.0003,8.0004")
    assert rc == 0 and "parking" in load_course(out_dir / "links.toml").places


def test_check_exits_1_when_there_is_something_to_fix(osm_file, tmp_path, capsys):
    rc, _, _ = run(capsys, "import-osm", str(osm_file), "--out", str(tmp_path / "c"), "--chargers", "0")
    assert rc == 0
    rc, out, _ = run(capsys, "check", str(tmp_path / "c"))
    assert rc == 1 and "PROBLEM chargers" in out


@pytest.mark.parametrize(("argv", "says"), [
    (["import-osm", "nowhere.osm", "--out", "x"], "cannot read"),
    (["import-osm", "{bad}", "--out", "x"], "not an OSM XML file"),
    (["import-osm", "{osm}", "--out", "x", "--place", "clubhouse"], "NAME=LAT,LON"),
    (["import-osm", "{osm}", "--out", "x", "--resolution", "0"], "resolution"),
    (["check", "no-such-course"], "neither a built-in course"),
    (["check", "{empty}"], "holds no course TOML"),
    (["render", "crescent-hill", "--out", "x.jpg"], "use a .png"),
    (["render", "crescent-hill", "--out", "{tmp}/x.png", "--routes", "clubhouse:tee-6"], "did you mean"),
    (["render", "crescent-hill", "--out", "{tmp}/x.png", "--routes", "clubhouse-tee-5"], "FROM:TO"),
    (["render", "crescent-hill", "--out", "{tmp}/no/such/dir/x.png"], "cannot write"),
])
def test_mistakes_get_a_clear_message_and_exit_2(argv, says, osm_file, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.osm").write_text("not xml at all")
    (tmp_path / "empty").mkdir()
    argv = [a.format(osm=osm_file, bad=tmp_path / "bad.osm", empty=tmp_path / "empty", tmp=tmp_path) for a in argv]
    rc, _, err = run(capsys, *argv)
    assert rc == 2 and says in err and err.startswith("fleet-course "), err


def test_the_console_script_checks_the_builtin_real_course():
    exe = Path(sys.executable).parent / "fleet-course"
    proc = subprocess.run([str(exe), "check", "crescent-hill"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "30 of 30 places reachable from the clubhouse" in proc.stdout
    proc = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "COMMAND" in proc.stderr and "Traceback" not in proc.stderr


def test_render_a_detail_with_what_check_found(tmp_path, capsys):
    png = tmp_path / "detail.png"
    rc, _out, _ = run(capsys, "render", "crescent-hill", "--out", str(png), "--area", "380,0,700,120", "--scale", "4",
                     "--check")
    assert rc == 0
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape[1] == 320 * 4  # the window's width at 4 px per metre
    assert np.all(img == (255, 0, 0), axis=-1).sum() > 20  # the narrow passage at the south edge is ringed
