"""``pcm-lite course {student,run,check,verify,grade,nbgrader,site}``: instructor tools for the notebooks.

Examples::

    pcm-lite course student --out /tmp/student         # student version of every notebook
    pcm-lite course run --only 00 -p SEED 1             # papermill run with a non-default parameter
    pcm-lite course run                                 # every notebook; updates notebooks/manifest.json
    pcm-lite course run --sweep                         # notebook 09 over the k and lambda grids -> one table
    pcm-lite course check                               # hygiene report; each .ipynb matches its .py
    pcm-lite course verify --only 00                    # checks fail on the stubs, pass with the solutions
    pcm-lite course grade sub/*/04_*.ipynb --csv g.csv  # instructor's checks restored; a CSV gradebook
    pcm-lite course site --out site/ --check            # the course as a website, checked in Chromium
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

from pcm_lite import course, paths
from pcm_lite.cli.common import HelpFormatter
from pcm_lite.course import site, site_check

TIMEOUT_HELP = f"per-cell timeout in seconds (default: {course.CELL_TIMEOUT_S})"
HELP = "instructor tools: build the student version, run every notebook"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Sub-commands ``student``, ``run``, ``check``, ``verify``, ``grade``, ``nbgrader``, ``site``."""
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    add = functools.partial(sub.add_parser, formatter_class=HelpFormatter)  # "(default: ...)" on every flag

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument(
            "--notebooks", default=None, help="folder of NN_*.ipynb (default: the repo's notebooks/)"
        )
        p.add_argument(
            "--only", nargs="+", default=None, metavar="NN", help="only these notebook numbers (default: all)"
        )

    p = add("student", help="build the student version (stubs, no instructor cells, no outputs)")
    common(p)
    p.add_argument("--out", required=True, help="output folder (required)")

    p = add("run", help="re-run notebooks with papermill; time them; update the manifest")
    common(p)
    p.add_argument("--out", default=None, help="output folder (default: results/course_run)")
    p.add_argument(
        "-p",
        "--parameter",
        nargs=2,
        action="append",
        default=[],
        metavar=("NAME", "VALUE"),
        help="override a parameter (value parsed as a Python literal, else a string; default: none)",
    )
    p.add_argument("--cwd", default=None, help="kernel working directory (default: each notebook's folder)")
    p.add_argument("--timeout", type=int, default=None, help=TIMEOUT_HELP)
    p.add_argument("--no-manifest", action="store_true", help="do not update notebooks/manifest.json")
    p.add_argument("--sweep", action="store_true", help="run notebook 09 over the k and lambda grids instead")
    p.add_argument(
        "--k", nargs="+", type=float, default=None, help="k values for --sweep (default: the course grid)"
    )
    p.add_argument(
        "--lambdas",
        nargs="+",
        type=float,
        default=None,
        help="lambda values for --sweep (default: the course grid)",
    )
    p.add_argument(
        "--grid", action="store_true", help="--sweep the full k x lambda grid (default: one at a time)"
    )

    p = add("check", help="hygiene report of every notebook; each .ipynb must match its jupytext .py")
    common(p)

    p = add("verify", help="prove each check cell fails on the stub and passes with the solution")
    common(p)
    p.add_argument("--timeout", type=int, default=None, help=TIMEOUT_HELP)

    p = add("grade", help="run student submissions with the instructor's check cells put back; score them")
    p.add_argument("files", nargs="+", help="notebooks to grade")
    p.add_argument("--timeout", type=int, default=None, help=TIMEOUT_HELP)
    p.add_argument(
        "--source",
        default=None,
        help="instructor notebook whose checks are restored by cell id (default: the course notebook of the "
        "same file name)",
    )
    p.add_argument(
        "--own-checks", action="store_true", help="run the submission's own checks instead (default: off)"
    )
    p.add_argument("--csv", default=None, help="write a CSV gradebook here (default: none)")

    p = add("nbgrader", help="write instructor copies with nbgrader cell metadata")
    common(p)
    p.add_argument("--out", required=True, help="output folder, e.g. source/<assignment> (required)")
    p = add(
        "site", help="build the course website from the notebooks, executed at build time (cached), offline"
    )
    common(p)
    p.add_argument("--out", default="site", help="output folder of the HTML site (default: site)")
    p.add_argument(
        "--force",
        action="store_true",
        help="write into an --out folder that course site did not make (replaces only same-named files)",
    )
    p.add_argument("--instructor", action="store_true", help="keep solutions and instructor notes")
    p.add_argument("--cache", default=None, help="cache of executed notebooks (default: .cache/site)")
    p.add_argument(
        "--check",
        action="store_true",
        help="then open every page in headless Chromium: console errors, images, equations, "
        "internal links, requests that leave the machine",
    )
    p.add_argument(
        "--screenshots",
        default=None,
        help="with --check: folder for screenshots of the landing page and notebook 05 (default: none)",
    )


def _site(args: argparse.Namespace, nbs: list[Path]) -> int:
    """``course site``: build, then optionally check in the browser."""
    report = site.build_site(args.out, instructor=args.instructor, cache=args.cache, notebooks=nbs,
                             force=args.force)
    print(report.summary())
    if not args.check:
        return 0
    shots = {}
    if args.screenshots:
        shots = {
            "index.html": Path(args.screenshots) / "landing.png",
            "notebooks/05_causal_ode_decoder.html": Path(args.screenshots) / "05_causal_ode_decoder.png",
        }
    results = site_check.check_site(args.out, shots)
    problems = [line for r in results for line in r.problems()]
    for line in problems:
        print(line)
    n_eq = sum(r.equations for r in results)
    print(
        f"checked {len(results)} pages in Chromium: {len(problems)} problem(s), {n_eq} typeset equations"
        + (f"; screenshots in {args.screenshots}" if args.screenshots else "")
    )
    return 1 if problems else 0


def _grade(args: argparse.Namespace) -> int:
    """``course grade``: each submission with the instructor's checks restored; optional CSV gradebook."""
    results = {}
    for f in args.files:
        source = None
        if not args.own_checks:
            source = Path(args.source) if args.source else course.notebooks_dir() / Path(f).name
            if not source.is_file():
                print(f"{f}: no instructor notebook {source} (use --source, or --own-checks)")
                return 1
        rows = course.grade(f, timeout=args.timeout or course.CELL_TIMEOUT_S, source=source)
        results[f] = rows
        score, top = sum(r["points"] for r in rows), sum(r["max_points"] for r in rows)
        how = f"checks of {source}" if source else "its own checks"
        print(f"{f}: {score:g}/{top:g} points, {sum(r['passed'] for r in rows)}/{len(rows)} checks ({how})")
        for r in rows:
            where = f"cell {r['cell']}" if r["cell"] is not None else "missing"
            print(f"  {r['id']} ({where}): {'passed' if r['passed'] else 'FAILED ' + r['error']}")
    if args.csv:
        print(f"gradebook: {course.write_gradebook(results, args.csv)}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Dispatch to the chosen action; return the exit code."""
    if args.action == "grade":
        return _grade(args)

    nbs = course.list_notebooks(args.notebooks, args.only)
    unpaired = [
        s
        for s in course.list_notebooks(args.notebooks, args.only, suffix=".py")
        if not s.with_suffix(".ipynb").is_file()
    ]
    if not nbs and not (args.action == "check" and unpaired) and not getattr(args, "sweep", False):
        print(f"no notebooks {args.only or ''} in {args.notebooks or course.notebooks_dir()}")
        return 1

    if args.action == "site":
        return _site(args, nbs)

    if args.action == "student":
        for p in course.build_student(args.out, nbs):
            print(f"wrote {p}")
        return 0

    if args.action == "nbgrader":
        out = Path(args.out)
        for src in nbs:
            print(f"wrote {course.save(course.nbgrader_notebook(course.load(src)), out / src.name)}")
        return 0

    if args.action == "check":
        bad = 0
        for p in nbs:
            probs = course.hygiene_problems(p)
            probs["pair"] = course.pair_problems(p)
            n = sum(len(v) for v in probs.values())
            bad += bool(n)
            size = p.stat().st_size / 1000
            n_ex = len(course.exercise_pairs(course.load(p))) if not probs["valid"] else 0
            print(f"{p.name}: {'OK' if not n else f'{n} problem(s)'} ({size:.0f} KB, {n_ex} exercises)")
            for k, v in probs.items():
                for msg in v:
                    print(f"  [{k}] {msg}")
        for s in unpaired:
            bad += 1
            print(f"{s.name}: 1 problem(s)")
            print(f"  [pair] {course.pair_problems(s)[0]}")
        man = course.load_manifest()
        listed = {e["notebook"] for e in man.get("notebooks", [])}
        for p in nbs:
            if p.name not in listed:
                print(
                    f"  [manifest] {p.name} has no measured time: "
                    f"run `pcm-lite course run --only {p.name[:2]}`"
                )
        return 1 if bad else 0

    if args.action == "verify":
        failed = 0
        for p in nbs:
            rep = course.verify_exercises(p, timeout=args.timeout or course.CELL_TIMEOUT_S)
            print(rep.summary())
            failed += not rep.ok
        return 1 if failed else 0

    # run
    params = {name: course.parse_value(value) for name, value in args.parameter}
    out = Path(args.out) if args.out else paths.results_dir() / "course_run"
    timeout = args.timeout or course.CELL_TIMEOUT_S
    if args.sweep:
        try:
            course.sweep(
                out / "sweep",
                ks=args.k or course.SWEEP_K_GRID,
                lambdas=args.lambdas or course.SWEEP_LAMBDA_GRID,
                parameters=params,
                grid=args.grid,
                folder=args.notebooks,
                cwd=args.cwd,
                timeout=timeout,
            )
        except (FileNotFoundError, ValueError) as err:
            print(f"sweep: {err}")
            return 1
        print(f"table: {out / 'sweep' / 'sweep.csv'}")
        return 0
    try:
        records = course.run_notebooks(
            out, args.only, params, cwd=args.cwd, folder=args.notebooks, timeout=timeout
        )
    except (FileNotFoundError, ValueError) as err:
        print(f"run: {err}")
        return 1
    rows = [
        {
            "notebook": r.notebook,
            "seconds": r.seconds,
            "ok": r.ok,
            "parameters": ", ".join(f"{k}={v!r}" for k, v in r.overrides.items()) or "defaults",
        }
        for r in records
    ]
    print(course.format_table(rows))
    (out / "manifest.json").write_text(
        json.dumps([r.__dict__ for r in records], indent=2, default=str) + "\n"
    )
    if not args.no_manifest and args.notebooks is None:
        if any(r.overrides for r in records):
            print("notebooks/manifest.json not updated (it records default-parameter runs only)")
        else:
            man = course.update_manifest(records)
            print(f"updated {course.manifest_path()} (total {man['total_seconds']} s)")
    return 0 if all(r.ok for r in records) else 1
