"""Obstacle verdicts of the perceive stage *inside a drive* (poses from our SfM, horizon and floor
evidence from the drive) against a labels.csv, per module and fused.

    .venv/bin/mapreview --workspace WS ingest demo v1 /tmp/g48/v1 --fps 0
    .venv/bin/mapreview --workspace WS process demo v1
    .venv/bin/python benchmarks/drive_obstacles.py WS demo v1 /tmp/g48/v1/labels.csv

Frame i of the version is row i of labels.csv (the drive's frames in order, as ingested with
``--fps 0``). Also prints the floor F1 against ``frame-N.floor.png`` masks beside labels.csv
when they are there (the demo drive's ground truth).
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import cv2
import numpy as np

from backend.evaluate_perception import COMBINATIONS, scores
from backend.workspace import Workspace
from perception.labels import Label


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("workspace", type=Path)
    parser.add_argument("site")
    parser.add_argument("version")
    parser.add_argument("labels", type=Path)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    ws = Workspace(args.workspace)
    store = ws.store()
    with store.reader() as con:
        vid = store.require_version(con, args.site, args.version)
        rows = con.execute("SELECT frame_idx, module, verdict, artifact FROM detections WHERE version_id = ?",
                           [vid]).fetchall()
    verdicts: dict[int, dict[str, bool]] = {}
    labels_png: dict[int, str] = {}
    for i, module, verdict, artifact in rows:
        verdicts.setdefault(i, {})[module] = verdict
        if module == "floor" and artifact:
            labels_png[i] = artifact
    truth_rows = list(csv.DictReader(args.labels.open()))
    truth = np.array([r["obstacle"] == "1" for r in truth_rows])
    keep = [i for i in range(len(truth)) if verdicts.get(i, {}).get("gap") is not None]
    t = truth[keep]
    result = {"frames": len(keep), "per_module": {}}
    for name, f in COMBINATIONS.items():
        p = np.array([f(verdicts[i]["gap"], verdicts[i]["dispersion"], verdicts[i]["depth"]) for i in keep])
        s = scores(float((p & t).sum()), float((p & ~t).sum()), float((~p & t).sum()), float((~p & ~t).sum()))
        result["per_module"][name] = s
        print(f"{name:<18} P {s['precision']:.3f}  R {s['recall']:.3f}  acc {s['accuracy']:.3f}  F1 {s['f1']:.3f}")
    f1s = []
    for i in keep:
        gt_path = args.labels.parent / truth_rows[i]["image"].replace(".color.png", ".floor.png")
        if i in labels_png and gt_path.exists():
            gt = cv2.imread(str(gt_path), cv2.IMREAD_GRAYSCALE) > 0
            lab = cv2.imread(str(ws.version_dir(args.site, args.version) / labels_png[i]), cv2.IMREAD_UNCHANGED)
            pred = cv2.resize((lab == Label.FLOOR).astype(np.uint8), gt.shape[::-1],
                              interpolation=cv2.INTER_NEAREST) > 0
            f1s.append(2 * (pred & gt).sum() / max(pred.sum() + gt.sum(), 1))
    if f1s:
        result["floor_f1"] = float(np.mean(f1s))
        print(f"floor F1 (mean of {len(f1s)} frames): {result['floor_f1']:.3f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
