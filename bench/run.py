"""Run every benchmark and write docs/benchmarks.md.

    python -m bench.run                 # everything
    python -m bench.run --only schemas  # one part (planner, families, startup, schemas, cart, dispatcher, traffic,
                                        #   fleetload, courses, recovery, web, viz)
    python -m bench.run --quick         # fewer repetitions, for a smoke run

Each part is a module of this package with ``run(quick: bool) -> list[Section]``. Its result is kept in
``docs/bench/<part>.md`` (with the machine facts of its run), and docs/benchmarks.md is assembled from every part
file, so one part can be rerun alone. A part that fails is reported instead of stopping the others.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time
import traceback

from .report import DOCS, Section, machine

PARTS = ("planner", "families", "startup", "schemas", "cart", "dispatcher", "traffic", "fleetload", "courses",
         "recovery", "web", "viz")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench.run", description=__doc__.splitlines()[0])
    p.add_argument("--only", help="comma-separated parts: " + ", ".join(PARTS))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=str(DOCS / "benchmarks.md"))
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", datefmt="%H:%M:%S", stream=sys.stdout)
    parts = args.only.split(",") if args.only else list(PARTS)
    results: dict[str, list[Section]] = {}
    failed = []
    for name in parts:
        t0 = time.time()
        print(f"== {name}", flush=True)
        try:
            module = importlib.import_module(f"bench.{name}")
            results[name] = module.run(args.quick)
        except Exception:
            failed.append(name)
            s = Section(f"{name}: FAILED")
            s.add("```\n" + traceback.format_exc()[-3000:] + "\n```")
            results[name] = [s]
            traceback.print_exc()
        print(f"== {name} done in {time.time() - t0:.0f} s", flush=True)
    parts_dir = DOCS / "bench"
    parts_dir.mkdir(parents=True, exist_ok=True)
    for name, secs in results.items():
        body = "\n".join(machine()) + "\n\n" + "\n".join(s.markdown() for s in secs)
        (parts_dir / f"{name}.md").write_text(body, encoding="utf-8")
    chunks = ["# Benchmarks", "", "Written by `make bench` (`python -m bench.run`); do not edit by hand. Each part "
              "below was measured in one run on the machine described at its top; speed goals are ratios measured "
              "side by side in that run.", ""]
    for name in PARTS:
        f = parts_dir / f"{name}.md"
        if f.exists():
            chunks += [f"# Part: {name}", "", f.read_text(encoding="utf-8")]
    with open(args.out, "w", encoding="utf-8") as out:
        out.write("\n".join(chunks))
    print(f"wrote {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
