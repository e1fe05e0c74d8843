"""Change objects under other settings, scored against synthetic sites' truth, without re-running
the compare stage: each site's per-point analysis (the slow part) is made once under its stored
registration and cached, then ``change_objects`` runs per setting.

    .venv/bin/python benchmarks/change_objects.py W1:random-1 W2:random-2 ... \\
        [--set min_similarity=0.4 --set max_move_m=4] [--cache DIR] [--pairs] [--false]

Prints, per site and in total over the sites: true (observable) changes, found, correctly
typed, false objects (and per 10 m), unobserved places reported. Sites come from
``mapreview demo [--layout random --seed S]`` and must have been compared (``eval changes``).
"""

from __future__ import annotations

import argparse
import pickle
import time
from contextlib import ExitStack
from dataclasses import fields, replace
from pathlib import Path

from backend.compare import load_analysis, load_comparison, load_views, open_drive
from backend.evaluate_changes import _match, _object_places, change_truth
from backend.workspace import Workspace
from reconstruction.appearance import AppearanceConfig, SameObject
from reconstruction.changes import ChangeConfig, change_objects, similarity

#: The settings the per-point analysis depends on (the cache is kept per their values).
ANALYSIS_FIELDS = ("voxel_m", "depth_tol_m", "depth_tol_rel", "depth_max_m", "min_free_votes", "free_ratio",
                   "distance_m")


def _value(field_type: str, text: str):
    return {"int": int, "float": float}.get(field_type, float)(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sites", nargs="+", help="WORKSPACE:SITE")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a ChangeConfig field")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/mapreview-analysis"))
    ap.add_argument("--false", action="store_true", help="list the false change objects")
    ap.add_argument("--geometry", action="store_true",
                    help="pair moves by shape and look alone, without the objects' images")
    ap.add_argument("--min-matches", type=int, default=AppearanceConfig().min_matches)
    ap.add_argument("--pairs", action="store_true",
                    help="print each removed/added pair the images were asked about: their agreeing matches, their "
                         "shape-and-look similarity, and the true changes they overlap")
    args = ap.parse_args()
    types = {f.name: f.type for f in fields(ChangeConfig)}
    changes = {}
    for item in args.set:
        key, _, text = item.partition("=")
        if key not in types:
            raise SystemExit(f"error: ChangeConfig has no field {key!r} ({', '.join(types)})")
        changes[key] = _value(types[key], text)
    cfg = replace(ChangeConfig(), **changes)
    args.cache.mkdir(parents=True, exist_ok=True)
    total = {k: 0.0 for k in ("changes_true", "changes_found", "changes_correct", "false_changes",
                              "unobserved_reported", "driven_m")}
    for spec in args.sites:
        root, _, site = spec.rpartition(":")
        ws = Workspace(Path(root))
        truth = change_truth(ws, site)
        comp = load_comparison(ws, site, truth.version_a, truth.version_b)
        if comp is None or comp.status != "registered":
            print(f"{spec}: not compared/registered; run `mapreview eval changes {site}` first")
            continue
        per_point = "-".join(f"{getattr(cfg, k):g}" for k in ANALYSIS_FIELDS)
        cached = args.cache / f"{Path(root).name}-{site}-{comp.states_path.parent.name}-{per_point}.pkl"
        if cached.exists():
            analysis = pickle.loads(cached.read_bytes())
        else:
            t0 = time.perf_counter()
            analysis = load_analysis(ws, site, truth.version_a, truth.version_b, comp.a_from_b, cfg)
            cached.write_bytes(pickle.dumps(analysis))
            print(f"{spec}: analysed in {time.perf_counter() - t0:.0f} s")
        with ExitStack() as stack:
            same = None
            if not args.geometry:
                drives = [stack.enter_context(open_drive(ws, site, v)) for v in (truth.version_a, truth.version_b)]
                views = load_views(ws, site, truth.version_a, truth.version_b, comp.a_from_b)
                same = SameObject(*drives, *views, replace(AppearanceConfig(), min_matches=args.min_matches))
                if args.pairs:
                    same = _printing(same, truth)
            objects = change_objects(analysis, cfg, same)
        r = truth.score(objects)
        for k in total:
            total[k] += r[k]
        wrong = [f"{p['object']} {p['expected']}→{'/'.join(p['reported_as']) or 'missed'}" for p in r["per_change"]
                 if p["counted"] and not p["correct"]]
        print(f"{spec}: true {r['changes_true']}, found {r['changes_found']}, correct {r['changes_correct']}, "
              f"false {r['false_changes']}, unobserved reported {r['unobserved_reported']}"
              + (f"; wrong: {', '.join(wrong)}" if wrong else ""))
        if args.false:
            for k in r["false_objects"]:
                o = objects[k - 1]
                moved = f", moved {o.distance_m:.2f} m" if o.distance_m is not None else ""
                print(f"    false #{k}: {o.kind} {o.label} at ({o.centre[0]:.2f}, {o.centre[1]:.2f}), size "
                      f"{' x '.join(f'{x:.2f}' for x in o.size)} m, {o.points} points{moved}")
    n = max(total["changes_true"], 1)
    print(f"total: true {total['changes_true']:.0f}, found {total['changes_found']:.0f} "
          f"({total['changes_found'] / n:.0%}), correct {total['changes_correct']:.0f} "
          f"({total['changes_correct'] / n:.0%}), false {total['false_changes']:.0f} "
          f"({total['false_changes'] / max(total['driven_m'], 1e-9) * 10:.2f} per 10 m), "
          f"unobserved reported {total['unobserved_reported']:.0f}   settings: {changes or 'defaults'}, moves by "
          + ("shape and look" if args.geometry else f"images (>= {args.min_matches} matches), then shape and look"))


def _printing(same: SameObject, truth):
    """``same``, printing each pair it is asked about with the true changes each side overlaps."""
    def truly(o) -> str:
        op = _object_places(o)
        hits = [f"{ch['object']}:{ch['change']}" for ch, places in zip(truth.changes, truth.places)
                if any(s in op and _match(op[s], p) for s, p in places.items())]
        return "/".join(hits) or "nothing"

    def ask(removed, added) -> int:
        n = same(removed, added)
        print(f"    removed {truly(removed)} & added {truly(added)} ({removed.label}): image matches {n}, "
              f"similarity {similarity(removed, added):.2f}")
        return n

    return ask


if __name__ == "__main__":
    main()
