"""``mapreview eval floor|vp|obstacles DATASET``: perception against ground truth.

Dataset layouts (``../shared/docs/DESIGN.md``):
- floor: ``images/NAME.*``, ``masks/NAME.png`` (255 = floor), optional ``ignore_masks/NAME.png``;
- vp: York Urban as in ``../shared/data/york-urban`` (``ground_truth.json`` + ``images/``);
- obstacles: a labelled image folder, ``labels.csv`` (``image,obstacle[,sparse]``) with the
  images in ``images/`` or beside it (the demo drive's sequence folders), optional
  ``camera-intrinsics.txt``.
Images are perceived in two worker processes (:mod:`backend.perception_pool`).
"""

from __future__ import annotations

import csv
import json
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from backend.errors import MapreviewError
from backend.perception_pool import perceiver, perception_map
from perception.depth import SceneHint
from perception.floor import floor_diagnostics
from perception.image import PerceptionError
from perception.obstacles import fuse
from perception.pipeline import PerceptionConfig
from reconstruction.frames import IMAGE_SUFFIXES, FrameSourceError, decode_image

if TYPE_CHECKING:
    from backend.workspace import Workspace


def _perceive_one(job: tuple[Path, float | None]):
    path, focal = job
    try:
        rgb = cv2.cvtColor(decode_image(path), cv2.COLOR_BGR2RGB)
        return path, rgb.shape[:2], perceiver()(rgb, SceneHint(focal_px=focal), what=str(path))
    except (FrameSourceError, PerceptionError) as exc:
        raise MapreviewError(str(exc)) from None


def perceive_all(jobs: list[tuple[Path, float | None]], cfg: PerceptionConfig,
                 progress: Callable[[int, int], None] | None = None) -> Iterable:
    """(path, input (H, W), Perception) for each (path, focal px or None), in order."""
    return perception_map(_perceive_one, jobs, cfg, progress=progress)


def scores(tp: float, fp: float, fn: float, tn: float) -> dict[str, float]:
    """Precision, recall, accuracy, F1 and IoU from counts (0 where undefined)."""
    p = tp / (tp + fp) if tp + fp else 0.0
    r = tp / (tp + fn) if tp + fn else 0.0
    total = tp + fp + fn + tn
    return {"precision": p, "recall": r, "accuracy": (tp + tn) / total if total else 0.0,
            "f1": 2 * p * r / (p + r) if p + r else 0.0, "iou": tp / (tp + fp + fn) if tp + fp + fn else 0.0}


def _select(items: list, stride: int, limit: int | None) -> list:
    return items[::stride][:limit]


def _floor_images(folder: Path, stride: int, limit: int | None) -> list[Path]:
    """A floor dataset's images (``images/``, sorted), every ``stride``-th up to ``limit``."""
    images = sorted(p for p in (folder / "images").glob("*") if p.suffix.lower() in IMAGE_SUFFIXES) \
        if (folder / "images").is_dir() else []
    if not images:
        raise MapreviewError(f"{folder}: no images/ with .jpg/.png files (a floor dataset has images/, masks/)")
    return _select(images, stride, limit)


def eval_floor(folder: Path, cfg: PerceptionConfig = PerceptionConfig(), *, stride: int = 1,
               limit: int | None = None, progress=None) -> dict:
    """Floor pixel scores per image (at full resolution, ignore masks honoured), averaged per
    scene group (the name without its trailing ``_fNNNNNN``) and overall, with the pooled-pixel
    scores and the paper's fragmentation / max ratio / mask dispersion."""
    images = _floor_images(folder, stride, limit)
    per_image, pooled = [], defaultdict(float)
    t0 = time.perf_counter()
    for path, (h0, w0), r in perceive_all([(p, None) for p in images], cfg, progress=progress):
        name = path.stem
        truth, ignore = read_floor_truth(folder, name, (h0, w0))
        pred = cv2.resize(r.floor.mask.astype(np.uint8), (w0, h0), interpolation=cv2.INTER_NEAREST) > 0
        masks = cv2.resize(r.floor.masks, (w0, h0), interpolation=cv2.INTER_NEAREST)
        k = ~ignore
        c = {"tp": float((pred & truth & k).sum()), "fp": float((pred & ~truth & k).sum()),
             "fn": float((~pred & truth & k).sum()), "tn": float((~pred & ~truth & k).sum())}
        for key, v in c.items():
            pooled[key] += v
        row = {"image": path.name, "group": scene_group(name), **scores(c["tp"], c["fp"], c["fn"], c["tn"]),
               **floor_diagnostics(masks, truth, ignore), "seconds": sum(r.timings.values())}
        per_image.append(row)
    keys = ("precision", "recall", "accuracy", "f1", "iou", "fragmentation", "max_ratio", "mask_dispersion")

    def mean(rows):
        return {k: float(np.mean([x[k] for x in rows])) for k in keys}

    groups = defaultdict(list)
    for row in per_image:
        groups[row["group"]].append(row)
    return {"dataset": str(folder), "images": len(per_image), **mean(per_image),
            "pooled": scores(pooled["tp"], pooled["fp"], pooled["fn"], pooled["tn"]),
            "per_group": {g: {"images": len(rows), **mean(rows)} for g, rows in sorted(groups.items())},
            "seconds_per_image": float(np.mean([x["seconds"] for x in per_image])),
            "wall_seconds_per_image": (time.perf_counter() - t0) / len(per_image), "per_image": per_image}


def free_run(floor: np.ndarray, ignore: np.ndarray | None = None, band: tuple[float, float] = (1 / 3, 2 / 3),
             min_stop: float = 0.01) -> float:
    """How far the floor runs free ahead: in the path's columns (the middle third), the share of
    the image's rows from the bottom up to the first stretch that is not floor, the median over
    those columns. 0..1. A stretch stops the run when it is at least ``min_stop`` of the image
    high (a floor mask's outline often leaves its border rows unlabelled; the issue's measure
    stops at the first pixel); ignored pixels neither stop it nor count as floor.

    Args:
        floor: (H, W) bool floor mask; ignore: (H, W) bool pixels not judged.
    """
    h, w = floor.shape
    c0 = int(round(band[0] * w))
    cols = slice(c0, max(int(round(band[1] * w)), c0 + 1))
    free = floor[:, cols] if ignore is None else floor[:, cols] | ignore[:, cols]
    blocked = (~free[::-1]).astype(np.int32)  # rows from the bottom up
    k = max(1, int(round(min_stop * h)))
    run = np.concatenate([np.zeros((1, blocked.shape[1]), np.int32), np.cumsum(blocked, axis=0)])
    stops = (run[k:] - run[:-k]) == k  # a blocked stretch of k rows starts here
    first = np.where(stops.any(axis=0), stops.argmax(axis=0), h)
    return float(np.median(first) / h)


def eval_freespace(folder: Path, cfg: PerceptionConfig = PerceptionConfig(), *, stride: int = 1,
                   limit: int | None = None, progress=None, blocked_below: float = 0.5) -> dict:
    """Free space in the driving path without hand labels, from any floor dataset's masks: per
    image the predicted and the true :func:`free_run`; ``mean_abs_error`` of the two, and the F1
    of "blocked in the lower half" (a free run under ``blocked_below``), overall and per scene
    group."""
    rows = []
    for path, (h0, w0), r in perceive_all([(p, None) for p in _floor_images(folder, stride, limit)], cfg,
                                          progress=progress):
        truth, ignore = read_floor_truth(folder, path.stem, (h0, w0))
        pred = cv2.resize(r.floor.mask.astype(np.uint8), (w0, h0), interpolation=cv2.INTER_NEAREST) > 0
        rows.append({"image": path.name, "group": scene_group(path.stem), "predicted": free_run(pred, ignore),
                     "true": free_run(truth, ignore)})

    def f1(part: list[dict], below: float) -> tuple[float, int]:
        said = np.array([x["predicted"] < below for x in part])
        true = np.array([x["true"] < below for x in part])
        tp, fp, fn = float((said & true).sum()), float((said & ~true).sum()), float((~said & true).sum())
        return (2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0), int(true.sum())

    def summary(part: list[dict]) -> dict:
        score, blocked = f1(part, blocked_below)
        # where the floor ends below mid-image in every image, "blocked in the lower half" is
        # always true: the lower quarter tells more
        quarter, blocked_quarter = f1(part, blocked_below / 2)
        return {"images": len(part), "mean_abs_error": float(np.mean([abs(x["predicted"] - x["true"]) for x in part])),
                "blocked": blocked, "blocked_f1": score, "blocked_lower_quarter": blocked_quarter,
                "blocked_lower_quarter_f1": quarter}

    groups = defaultdict(list)
    for row in rows:
        groups[row["group"]].append(row)
    return {"dataset": str(folder), **summary(rows), "blocked_below": blocked_below,
            "per_group": {g: summary(v) for g, v in sorted(groups.items())}, "per_image": rows}


def format_freespace(r: dict) -> str:
    """:func:`eval_freespace`'s figures as a table, per group and overall."""
    head = f"{'group':<28} {'images':>6} {'MAE':>6} {'blocked':>7} {'F1':>6} {'quarter':>7} {'F1':>6}"
    def line(name, x):
        return (f"{name:<28} {x['images']:>6} {x['mean_abs_error']:6.3f} {x['blocked']:>7} {x['blocked_f1']:6.3f} "
                f"{x['blocked_lower_quarter']:>7} {x['blocked_lower_quarter_f1']:6.3f}")
    return "\n".join([head] + [line(g, x) for g, x in r["per_group"].items()] + [line("all", r)])


def scene_group(name: str) -> str:
    """The scene group of a floor dataset's image name: the name without its ``_fNNNNNN``."""
    return name.rsplit("_f", 1)[0]


def read_floor_truth(folder: Path, name: str, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) bool true floor and ignored pixels (none without an ignore mask) of image ``name``
    of a floor dataset, checked against its image's (H, W) ``shape``."""
    ignore = folder / "ignore_masks" / f"{name}.png"
    return (_read_mask(folder / "masks" / f"{name}.png", shape),
            _read_mask(ignore, shape) if ignore.exists() else np.zeros(shape, bool))


def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise MapreviewError(f"{path}: missing or unreadable mask")
    if m.shape != shape:
        raise MapreviewError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, its image {shape[1]}x{shape[0]}")
    return m > 127


def eval_vp(folder: Path, cfg: PerceptionConfig = PerceptionConfig(), *, stride: int = 1, limit: int | None = None,
            progress=None) -> dict:
    """Angular error (degrees, through K) of the fused forward VP and of the edge-only and
    depth-only VPs (Table 4's ablation) to the nearest ground-truth VP, York Urban style."""
    K, truth = read_vp_truth(folder / "ground_truth.json")
    names = _select(sorted(truth), stride, limit)
    paths = []
    for n in names:
        found = [p for p in (folder / "images").glob(f"{n}.*") if p.suffix.lower() in IMAGE_SUFFIXES]
        if not found:
            raise MapreviewError(f"{folder / 'images'}: no image for {n} of ground_truth.json")
        paths.append(found[0])
    errors: dict[str, list[float]] = {"fused": [], "edge": [], "depth": []}
    per_image, secs = [], []
    for (path, _shape, r), n in zip(perceive_all([(p, K[0, 0]) for p in paths], cfg, progress=progress), names):
        dirs = truth[n]
        row = {"image": path.name}
        for kind, pt in (("fused", r.fused_vp), ("edge", r.edge_vp), ("depth", r.depth_vp)):
            e = 90.0 if pt is None else vp_angular_error(np.asarray(pt) * r.scale, K, dirs)
            errors[kind].append(e)
            row[f"{kind}_deg"] = e
        per_image.append(row)
        secs.append(sum(r.timings.values()))

    def summary(e):
        e = np.asarray(e)
        return {"median_deg": float(np.median(e)), "mean_deg": float(e.mean()), "under_2deg": float(np.mean(e < 2)),
                "under_5deg": float(np.mean(e < 5)), "under_10deg": float(np.mean(e < 10))}

    return {"dataset": str(folder), "images": len(names), **summary(errors["fused"]),
            "per_method": {k: summary(v) for k, v in errors.items()},
            "seconds_per_image": float(np.mean(secs)), "per_image": per_image}


def read_vp_truth(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A York Urban style ``ground_truth.json``: K (3, 3) pixels, and per image name its (N, 3)
    ground-truth VP directions (camera frame, y up).

    Raises:
        MapreviewError: naming the file and what is wrong with it.
    """
    if not path.exists():
        raise MapreviewError(f"{path}: missing (a VP dataset has ground_truth.json and images/)")
    form = '{"K": 3x3, "images": {NAME: {"vp_directions_cam_yup": [[x, y, z], ...]}}}'
    try:
        gt = json.loads(path.read_text())
        K = np.asarray(gt["K"], float)
        images = gt["images"]
        truth = {str(n): np.asarray(v["vp_directions_cam_yup"], float) for n, v in images.items()}
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise MapreviewError(f"{path}: not a VP ground truth {form} ({type(exc).__name__}: {exc})") from None
    if K.shape != (3, 3):
        raise MapreviewError(f"{path}: K is {list(K.shape)}, not 3x3")
    for n, d in truth.items():
        if d.ndim != 2 or d.shape[1] != 3 or not len(d):
            raise MapreviewError(f"{path}: {n}: vp_directions_cam_yup is {list(d.shape)}, not N x 3")
    return K, truth


def vp_angular_error(vp_px: np.ndarray, K: np.ndarray, directions_yup: np.ndarray) -> float:
    """Degrees between the ray of pixel ``vp_px`` and the nearest of the (3, 3) ground-truth VP
    directions (camera frame with y up, sign-free)."""
    ray = np.linalg.inv(K) @ np.array([vp_px[0], vp_px[1], 1.0])
    ray = ray * [1.0, -1.0, 1.0]
    ray /= np.linalg.norm(ray)
    d = directions_yup / np.linalg.norm(directions_yup, axis=1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip(np.abs(d @ ray).max(), -1, 1))))


@dataclass
class LabelledImages:
    """A labelled image folder (DESIGN.md)."""

    paths: list[Path]
    obstacle: list[bool]
    sparse: list[bool | None]
    focal_px: float | None


def read_labelled_images(folder: Path, stride: int = 1, limit: int | None = None) -> LabelledImages:
    """Read ``labels.csv`` (``image,obstacle[,sparse]``) and find its images."""
    csv_path = folder / "labels.csv"
    if not csv_path.exists():
        raise MapreviewError(f"{csv_path}: missing (a labelled image folder has labels.csv: image,obstacle[,sparse])")
    base = folder / "images" if (folder / "images").is_dir() else folder
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        if not reader.fieldnames or not {"image", "obstacle"} <= set(reader.fieldnames):
            raise MapreviewError(f"{csv_path}: the header must be image,obstacle[,sparse], got {reader.fieldnames}")
        rows = list(reader)
    rows = _select(rows, stride, limit)
    paths, obstacle, sparse = [], [], []
    for i, row in enumerate(rows, start=2):
        if row["obstacle"] not in ("0", "1"):
            raise MapreviewError(f"{csv_path}:{i}: obstacle must be 0 or 1, got {row['obstacle']!r}")
        path = base / row["image"]
        if not path.exists():
            raise MapreviewError(f"{csv_path}:{i}: image {path} not found")
        paths.append(path)
        obstacle.append(row["obstacle"] == "1")
        sparse.append(row.get("sparse") == "1" if row.get("sparse") not in (None, "") else None)
    k_path = folder / "camera-intrinsics.txt"
    focal = float(np.loadtxt(k_path)[0, 0]) if k_path.exists() else None
    return LabelledImages(paths, obstacle, sparse, focal)


def reviewed_images(workspace: Workspace, site: str, version: str) -> LabelledImages:
    """A version's reviewed frames as a labelled image set: each frame's latest review says
    whether an obstacle stands in its path (:func:`backend.review.review_truth`); the focal
    length is the registered frames' median (pixels, at the frames' size)."""
    from backend.mapview import load_frames
    from backend.review import latest_reviews

    reviews = latest_reviews(workspace, site, version)
    frames = {f.idx: f for f in load_frames(workspace, site, version)}
    rows = [(frames[i].image, r["obstacle"]) for i, r in sorted(reviews.items()) if r["obstacle"] is not None]
    if not rows:
        raise MapreviewError(f"{site}/{version} has no reviewed frames to score against (review frames in the "
                             "viewer's frame inspector first)")
    focals = [f.K[0, 0] for f in frames.values() if f.K is not None]
    return LabelledImages([p for p, _ in rows], [t for _, t in rows], [None] * len(rows),
                          float(np.median(focals)) if focals else None)


#: The module combinations of the paper's Table 5, as functions of (gap, dispersion, depth).
COMBINATIONS: dict[str, Callable[[bool, bool, bool], bool]] = {
    "gap": lambda g, s, d: g,
    "dispersion": lambda g, s, d: s,
    "depth": lambda g, s, d: d,
    "gap+dispersion": lambda g, s, d: g and s,
    "gap+depth": lambda g, s, d: g and d,
    "dispersion+depth": lambda g, s, d: s and d,
    "fused": fuse,
}


def eval_obstacles(folder: Path | LabelledImages, cfg: PerceptionConfig = PerceptionConfig(), *, stride: int = 1,
                   limit: int | None = None, progress=None) -> dict:
    """"Obstacle in the driving path" scores of the fused verdict, of each module and each pair
    (pairs: obstacle when both say so), and of the fused verdict on sparse-obstacle frames; with
    them, what calling every frame an obstacle scores (``always_obstacle``: F1 says little where
    most frames hold one). Single-image perception on a labelled image folder, or on images
    already labelled (e.g. a version's reviews, :func:`reviewed_images`)."""
    if isinstance(folder, LabelledImages):
        data = LabelledImages(*(_select(x, stride, limit) for x in (folder.paths, folder.obstacle, folder.sparse)),
                              folder.focal_px)
        source = "labelled images"
    else:
        data, source = read_labelled_images(folder, stride, limit), str(folder)
    votes, per_image, secs = [], [], []
    for (path, _, r), truth, sp in zip(perceive_all([(p, data.focal_px) for p in data.paths], cfg,
                                                    progress=progress), data.obstacle, data.sparse):
        v = r.verdicts
        votes.append((v.gap, v.dispersion, v.depth))
        per_image.append({"image": path.name, "obstacle": truth, "sparse": sp, "gap_x": v.gap_x, "gap": v.gap,
                          "dispersion_x": v.dispersion_x, "dispersion": v.dispersion, "depth": v.depth,
                          "fused": v.fused, "obstacles": len(v.obstacles)})
        secs.append(sum(r.timings.values()))
    truth = np.array(data.obstacle)

    def score(pred: np.ndarray, keep: np.ndarray | None = None) -> dict:
        t, p = (truth, pred) if keep is None else (truth[keep], pred[keep])
        out = scores(float((p & t).sum()), float((p & ~t).sum()), float((~p & t).sum()), float((~p & ~t).sum()))
        out.pop("iou")
        return {"frames": int(len(t)), **out}

    per_module = {name: score(np.array([f(*x) for x in votes], bool)) for name, f in COMBINATIONS.items()}
    fused = np.array([f["fused"] for f in per_image], bool)
    sparse_known = [s for s in data.sparse if s is not None]
    result = {"dataset": source, "frames": len(per_image), **{k: v for k, v in per_module["fused"].items()
                                                                   if k != "frames"},
              "per_module": per_module, "always_obstacle": score(np.ones(len(truth), bool)),
              "seconds_per_frame": float(np.mean(secs)), "per_image": per_image}
    if sparse_known:
        sp = np.array([bool(s) for s in data.sparse])
        # Sparse-obstacle frames against the free frames (dense-obstacle frames left out), and
        # the other way round; a kind no frame has is left out.
        if sp.any():
            result["sparse"] = score(fused, sp | ~truth)
        if (truth & ~sp).any():
            result["dense"] = score(fused, ~sp)
    return result


def format_floor(r: dict) -> str:
    """:func:`eval_floor`'s figures as a table: overall (mean of images, pooled) and per group."""
    head = (f"{'group':<28} {'images':>6} {'P':>6} {'R':>6} {'acc':>6} {'F1':>6} {'IoU':>6} {'frag':>6} "
            f"{'maxr':>6} {'disp':>8}")
    def line(name, x):
        return (f"{name:<28} {x['images']:>6} {x['precision']:6.3f} {x['recall']:6.3f} {x['accuracy']:6.3f} "
                f"{x['f1']:6.3f} {x['iou']:6.3f} {x['fragmentation']:6.2f} {x['max_ratio']:6.3f} "
                f"{x['mask_dispersion']:8.5f}")
    rows = [head] + [line(g, x) for g, x in r["per_group"].items()] + [line("all (mean of images)", r)]
    p = r["pooled"]
    rows.append(f"{'all (pooled pixels)':<28} {r['images']:>6} {p['precision']:6.3f} {p['recall']:6.3f} "
                f"{p['accuracy']:6.3f} {p['f1']:6.3f} {p['iou']:6.3f}")
    rows.append(f"seconds per image (perception, at the analysis size): {r['seconds_per_image']:.3f}")
    return "\n".join(rows)


def format_vp(r: dict) -> str:
    """:func:`eval_vp`'s figures: fused, edge-only and depth-only VPs (the paper's Table 4)."""
    rows = [f"{'VP':<8} {'median':>7} {'mean':>7} {'<2deg':>6} {'<5deg':>6} {'<10deg':>6}"]
    for name, x in r["per_method"].items():
        rows.append(f"{name:<8} {x['median_deg']:7.2f} {x['mean_deg']:7.2f} {x['under_2deg']:6.2f} "
                    f"{x['under_5deg']:6.2f} {x['under_10deg']:6.2f}")
    rows.append(f"{r['images']} images; seconds per image: {r['seconds_per_image']:.3f}")
    return "\n".join(rows)


def format_obstacles(r: dict) -> str:
    """:func:`eval_obstacles`'s figures: each module, each pair and the fusion (Table 5)."""
    rows = [f"{'modules':<18} {'P':>6} {'R':>6} {'acc':>6} {'F1':>6}"]
    for name, x in [*r["per_module"].items(), ("always obstacle", r["always_obstacle"])]:
        rows.append(f"{name:<18} {x['precision']:6.3f} {x['recall']:6.3f} {x['accuracy']:6.3f} {x['f1']:6.3f}")
    for key in ("sparse", "dense"):
        if key in r:
            x = r[key]
            rows.append(f"fused, {key + ' vs free':<10} {x['precision']:6.3f} {x['recall']:6.3f} {x['accuracy']:6.3f} "
                        f"{x['f1']:6.3f}  ({x['frames']} frames)")
    rows.append(f"{r['frames']} frames; seconds per frame: {r['seconds_per_frame']:.3f}")
    return "\n".join(rows)
