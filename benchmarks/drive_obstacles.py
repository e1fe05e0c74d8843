"""Obstacle verdicts of the perceive stage *inside a drive* (poses from our SfM, horizon and floor
evidence from the drive) against a labels.csv, per module and fused.

    .venv/bin/mapreview --workspace WS ingest demo v1 /tmp/g48/v1 --fps 0
    .venv/bin/mapreview --workspace WS process demo v1
    .venv/bin/python benchmarks/drive_obstacles.py WS demo v1 /tmp/g48/v1/labels.csv

Frames are matched to labels.csv's rows by their source file name (the ``image`` column), so a
version ingested with a frame rate or with frames dropped is scored on the frames it has; it
prints how many were scored. Also prints the floor F1 against ``frame-N.floor.png`` masks beside
labels.csv when they are there (the demo drive's ground truth).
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
        rows = con.execute("SELECT d.frame_idx, d.module, d.verdict, d.artifact, f.source_name FROM detections d "
                           "JOIN frames f ON f.version_id = d.version_id AND f.idx = d.frame_idx "
                           "WHERE d.version_id = ?", [vid]).fetchall()
    verdicts: dict[str, dict[str, bool]] = {}
    labels_png: dict[str, str] = {}
    for _, module, verdict, artifact, source in rows:
        name = Path(source).name
        verdicts.setdefault(name, {})[module] = verdict
        if module == "floor" and artifact:
            labels_png[name] = artifact
    truth_rows = [r for r in csv.DictReader(args.labels.open())]
    scored = [r for r in truth_rows if verdicts.get(r["image"], {}).get("gap") is not None]
    print(f"scored {len(scored)} of the {len(truth_rows)} labelled frames ({len(verdicts)} frames have verdicts)")
    t = np.array([r["obstacle"] == "1" for r in scored])
    keep = [r["image"] for r in scored]
    result = {"frames": len(keep), "per_module": {}}
    for name, f in COMBINATIONS.items():
        p = np.array([f(verdicts[i]["gap"], verdicts[i]["dispersion"], verdicts[i]["depth"]) for i in keep])
        s = scores(float((p & t).sum()), float((p & ~t).sum()), float((~p & t).sum()), float((~p & ~t).sum()))
        result["per_module"][name] = s
        print(f"{name:<18} P {s['precision']:.3f}  R {s['recall']:.3f}  acc {s['accuracy']:.3f}  F1 {s['f1']:.3f}")
    f1s = []
    for i in keep:
        gt_path = args.labels.parent / i.replace(".color.png", ".floor.png")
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
