"""The ``mapreview`` command line.

Every command takes ``--workspace PATH`` (default ``$MAPREVIEW_WORKSPACE`` or
``./mapreview-workspace``). User errors print one ``error:`` line naming the file or object and
exit with status 2; ``--debug`` shows the traceback as well.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import traceback
from pathlib import Path

from backend.errors import MapreviewError
from backend.workspace import Workspace, check_name
from perception.image import PerceptionError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 640x480, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"image size {text} is too small")
    return w, h


def _intrinsics(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or values[0] <= 0 or values[1] <= 0:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY in pixels, e.g. 525,525,320,240, got {text!r}")
    return values  # type: ignore[return-value]


def _drive_config(args: argparse.Namespace):
    from data.demo_drive import DriveConfig

    w, h = args.size
    return DriveConfig(seed=args.seed, frames=args.frames, width=w, height=h, layout=args.layout)


def cmd_demo(args: argparse.Namespace) -> int:
    from backend.demo import run_demo
    from backend.status import format_status, workspace_status

    ws = Workspace.resolve(args.workspace)
    access = None if args.no_view else _access(args)  # a bad --users file is told before minutes of work
    result = run_demo(ws, _drive_config(args))
    status = workspace_status(ws)
    print(format_status({**status, "sites": [s for s in status["sites"] if s["name"] == result["site"]],
                         "failures": []}))
    print(f"\ndemo drive (ground truth): {result['drive']}")
    for v in result["versions"]:
        print(f"frames of {result['site']}/{v}: {ws.version_dir(result['site'], v)}")
    print(f"store: {ws.db_path}")
    for v, files in result["exports"].items():
        print(f"map of {result['site']}/{v}: " + ", ".join(files))
    if not args.no_view:
        from viewer.app import serve

        serve(ws, host=args.host, port=args.port, site=result["site"], access=access)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from backend.bench import format_bench, run_bench
    from backend.demo import ensure_demo_drive
    from backend.evaluate import link_frames, read_sequence
    from data.demo_drive import make_site

    ws = Workspace.resolve(args.workspace)
    cfg = _drive_config(args)
    drive, site = ensure_demo_drive(ws, cfg), make_site(cfg)
    drives = [(f"bench-{site.name}", [(v, drive / v) for v in site.layout.versions])]
    for folder in args.sequence:
        folder = Path(folder).expanduser().resolve()
        seq = read_sequence(folder, limit=args.limit)
        images = link_frames(seq, ws.sources_dir / f"bench-{folder.name}")
        k_file = images / "camera-intrinsics.txt"
        if (folder / k_file.name).exists() and not k_file.exists():  # the pose stage reads K beside the frames
            k_file.symlink_to(folder / k_file.name)
        drives.append((f"bench-{folder.name}", [("v1", images)]))
    result = run_bench(ws, drives)
    print(format_bench(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_dict(), indent=1))
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from viewer.app import serve

    access = _access(args)
    serve(Workspace.resolve(args.workspace), host=args.host, port=args.port, site=args.site, version=args.version,
          point_budget=args.point_budget, access=access)
    return 0


def _access(args: argparse.Namespace):
    from viewer.access import Access

    return Access.from_options(args.host, token=args.token, users=args.users)


def cmd_generate(args: argparse.Namespace) -> int:
    from data.demo_drive import generate_site

    out = Path(args.out)
    site = generate_site(out, _drive_config(args))
    for v, s in site["render_seconds"].items():
        print(f"{out / v}: rendered in {s:.1f} s")
    print(f"{out / 'site.json'}: {len(site['changes'])} changes between versions")
    return 0


def cmd_ingest(args: argparse.Namespace) -> int:
    from backend.ingest import INGEST, IngestConfig
    from backend.stage import StageContext, run_stage

    ws = Workspace.resolve(args.workspace)
    cfg = IngestConfig(source=str(Path(args.path).expanduser().resolve()), fps=args.fps, blur_ratio=args.blur_ratio,
                       max_frames=args.max_frames)
    ctx = StageContext(ws, check_name("site", args.site), check_name("version", args.version), "ingest", cfg,
                       force=args.force)
    summary = run_stage(ctx, INGEST)
    if summary is None:
        print(f"{args.site}/{args.version}: already ingested from {cfg.source} with these settings; nothing to do")
    else:
        skipped = len(summary["skipped"])
        print(f"{args.site}/{args.version}: {summary['frames']} frames ingested from {cfg.source}"
              + (f" ({skipped} skipped, see notes above)" if skipped else ""))
    return 0


def _pose_config(args: argparse.Namespace, camera_height_default: float | None):
    from dataclasses import replace

    from backend.pose import PoseConfig
    from reconstruction.sfm import with_intrinsics

    cfg = PoseConfig()
    height = camera_height_default if args.camera_height is None else args.camera_height
    sfm = replace(cfg.sfm, mapper=args.mapper, matcher=args.matcher,
                  refine_intrinsics=True if args.refine_intrinsics else None,
                  deterministic=args.deterministic or cfg.sfm.deterministic)
    if args.intrinsics is not None:
        sfm = with_intrinsics(sfm, args.intrinsics)
    return replace(cfg, sfm=sfm,
                   align=replace(cfg.align, camera_height_m=None if height == 0 else height, speed_m_s=args.speed,
                                 scale_factor=args.scale_factor, camera_height_given=bool(args.camera_height)))


#: Frames whose depth checks a pixel's when more than one must agree (``--agreeing-views``).
TWO_VIEW_CHECKS = 8


def _depth_config(args: argparse.Namespace):
    from dataclasses import replace

    from backend.depth import DepthConfig

    cfg = DepthConfig(backend=args.dense_depth, model=args.depth_model)
    stereo = cfg.stereo
    if args.depth_width:
        stereo = replace(stereo, width=args.depth_width)
    if args.agreeing_views is not None:
        if args.agreeing_views < 1:
            raise MapreviewError(f"--agreeing-views must be 1 or more, not {args.agreeing_views}")
        stereo = replace(stereo, min_agree=args.agreeing_views,
                         check_views=TWO_VIEW_CHECKS if args.agreeing_views > 1 else stereo.check_views)
    return replace(cfg, stereo=stereo)


def cmd_export(args: argparse.Namespace) -> int:
    from backend.export import export_map, parse_labels

    ws = Workspace.resolve(args.workspace)
    if args.format == "bcf":
        from backend.bcf import export_bcf

        out = export_bcf(ws, args.site, args.version, Path(args.out).expanduser(), bcf_version=args.bcf_version,
                         overwrite=args.force)
        print(out)
        return 0
    from backend.progress import progress_bar

    with progress_bar(100, f"export {args.format}", "%", bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}") as bar:
        def progress(step: str, fraction: float) -> None:
            bar.n = round(100 * fraction)
            bar.set_postfix_str(step)

        files = export_map(ws, args.site, args.version, args.format, Path(args.out).expanduser(),
                           overwrite=args.force, labels=parse_labels(args.labels), max_faces=args.max_faces,
                           max_points=args.max_points, progress=progress)
    for f in files:
        print(f)
    return 0


def cmd_process(args: argparse.Namespace) -> int:
    from backend.perceive import PerceiveConfig
    from backend.pipeline import process_drives
    from backend.pose import PoseConfig

    ws = Workspace.resolve(args.workspace)
    if not args.boundaries and (ws.root / "obstacle-boundaries.json").exists():
        args.boundaries = str(ws.root / "obstacle-boundaries.json")  # refitted by `train-obstacles`
    configs = {"pose": _pose_config(args, PoseConfig().align.camera_height_m), "depth": _depth_config(args),
               "perceive": PerceiveConfig(perception=_perception_config(args))}
    done = process_drives(ws, args.site, args.version, configs=configs, force=tuple(args.force or ()), until=args.until)
    store = ws.store()
    for version, results in done.items():
        for name, summary in results.items():
            text = "already done" if summary is None else "done"
            if name == "compare" and summary is not None:
                text = (f"with {summary['reference']}: " + (", ".join(f"{n} {k}" for k, n in summary["changes"].items())
                        if summary["status"] == "registered" else f"not registered ({summary['reason']})"))
            print(f"{args.site}/{version} {name}: {text}")
        with store.reader() as con:
            alignment = store.alignment(con, store.require_version(con, args.site, version))
        for warning in [] if alignment is None else alignment.warnings():
            print(f"warning: {args.site}/{version}: {warning}", file=sys.stderr)
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from backend.compare import compare_versions, format_comparison, load_comparison

    ws = Workspace.resolve(args.workspace)
    summary = compare_versions(ws, args.site, args.a, args.b, force=args.force)
    comparison = load_comparison(ws, args.site, args.a, args.b)
    print(format_comparison(comparison) + ("" if summary is not None else "\n(already compared; --force to redo)"))
    if comparison.status != "registered":
        raise MapreviewError(f"{args.site}/{args.b} cannot be registered to {args.a}: {comparison.reason}")
    return 0


def cmd_import_bcf(args: argparse.Namespace) -> int:
    from backend.bcf import import_bcf

    ws = Workspace.resolve(args.workspace)
    result = import_bcf(ws, args.site, args.version, Path(args.file).expanduser())
    print(f"{args.file}: {result.added} topics added, {result.updated} updated in {args.site}/{args.version}")
    return 0


def cmd_frames(args: argparse.Namespace) -> int:
    ws = Workspace.resolve(args.workspace)
    store = ws.store()
    with store.reader() as con:
        vid = store.require_version(con, args.site, args.version)
        where = "AND registered IS NOT TRUE" if args.unregistered else ""
        rows = con.execute(f"SELECT idx, source_name, timestamp_s, registered, num_points, reproj_error_px, "
                           f"unregistered_reason FROM frames WHERE version_id = ? {where} ORDER BY idx", [vid]).fetchall()
    print(f"{'frame':>5}  {'time s':>8}  {'posed':<5}  {'points':>6}  {'err px':>6}  source / reason")
    for idx, name, t, reg, npts, err, reason in rows:
        posed = "-" if reg is None else ("yes" if reg else "no")
        print(f"{idx:>5}  {'' if t is None else f'{t:8.2f}':>8}  {posed:<5}  {'' if npts is None else npts:>6}  "
              f"{'' if err is None else f'{err:6.2f}':>6}  {name}" + (f": {reason}" if reason else ""))
    print(f"{len(rows)} frames" + (" not registered" if args.unregistered else ""))
    return 0


def _perception_config(args: argparse.Namespace):
    from dataclasses import replace

    from perception.presets import preset
    from perception.training import load_boundaries

    cfg = preset(args.preset)
    backends = replace(cfg.backends, sam_encoder=args.sam_encoder, sam_decoder=args.sam_decoder,
                       depth_model=args.depth_model)
    if args.segmentation:  # a backend named overrides the preset's
        backends = replace(backends, segmentation=args.segmentation)
    if args.depth:
        backends = replace(backends, depth=args.depth)
    cfg = replace(cfg, backends=backends)
    if args.boundaries:
        gap, dispersion = load_boundaries(Path(args.boundaries))
        cfg = replace(cfg, obstacles=replace(cfg.obstacles, gap=gap, dispersion=dispersion))
    return cfg


def cmd_eval(args: argparse.Namespace) -> int:
    from backend.evaluate import eval_poses, format_poses

    if args.kind == "changes":
        from backend.evaluate_changes import eval_changes, format_changes

        result = eval_changes(Workspace.resolve(args.workspace), args.dataset or "demo")
        print(format_changes(result))
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=1))
        return 0
    if args.from_reviews:
        if args.kind != "obstacles" or args.dataset is not None:
            raise MapreviewError("--from-reviews SITE VERSION scores `eval obstacles` against a version's reviews, "
                                 "with no DATASET")
        from backend.evaluate_perception import reviewed_images

        site, version = args.from_reviews
        dataset = reviewed_images(Workspace.resolve(args.workspace), site, version)
    elif args.dataset is None:
        raise MapreviewError(f"eval {args.kind} needs a DATASET folder")
    else:
        dataset = Path(args.dataset).expanduser().resolve()
    if args.kind == "fusion":
        from backend.evaluate_fusion import eval_fusion, format_fusion
        from backend.perceive import PerceiveConfig

        result = eval_fusion(dataset, stride=args.stride, limit=args.limit, depth=_depth_config(args),
                             pose=_pose_config(args, None), perceive=PerceiveConfig(perception=_perception_config(args)),
                             self_calibrate=args.self_calibrate)
        print(format_fusion(result))
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=1))
        return 0
    if args.kind != "poses":
        from backend import evaluate_perception as ep
        from backend.progress import progress_bar

        run, fmt = {"floor": (ep.eval_floor, ep.format_floor), "freespace": (ep.eval_freespace, ep.format_freespace),
                    "vp": (ep.eval_vp, ep.format_vp),
                    "obstacles": (ep.eval_obstacles, ep.format_obstacles)}[args.kind]
        with progress_bar(None, f"eval {args.kind}", "image") as bar:
            def progress(done: int, total: int) -> None:
                bar.total = total
                bar.update(done - bar.n)
            result = run(dataset, _perception_config(args), stride=args.stride, limit=args.limit, progress=progress)
        result["preset"] = args.preset
        if args.from_reviews:
            result["dataset"] = "reviews of " + "/".join(args.from_reviews)
        print(f"preset: {args.preset}; {result.get('dataset')}")
        print(fmt(result))
        if args.json:
            Path(args.json).write_text(json.dumps(result, indent=1))
        return 0
    # Camera height: the demo drive says its own (drive.json); elsewhere only when given.
    result = eval_poses(dataset, _pose_config(args, None), stride=args.stride, limit=args.limit,
                        self_calibrate=args.self_calibrate)
    print(format_poses(result))
    for name, reason in result["unregistered"].items():
        print(f"  not registered: {name}: {reason}")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


def cmd_train_obstacles(args: argparse.Namespace) -> int:
    from backend.evaluate_perception import eval_obstacles, scores
    from perception.training import fit_boundary, save_boundaries

    cfg = _perception_config(args)
    xs = {"gap": [], "dispersion": []}
    ys = []
    for folder in args.datasets:
        r = eval_obstacles(Path(folder).expanduser().resolve(), cfg)
        for row in r["per_image"]:
            xs["gap"].append(row["gap_x"])
            xs["dispersion"].append(row["dispersion_x"])
            ys.append(row["obstacle"])
        print(f"{folder}: {r['frames']} frames")
    import numpy as np

    y = np.array(ys, bool)
    source = f"train-obstacles on {', '.join(args.datasets)} ({len(y)} frames, C={args.c})"
    fitted = {name: fit_boundary(np.array(x), y, args.c, source) for name, x in xs.items()}
    report = {}
    for name, b in fitted.items():
        old = getattr(cfg.obstacles, name)
        for label, boundary in (("before", old), ("after", b)):
            pred = np.array([boundary.decide(v) for v in xs[name]])
            f1 = scores(float((pred & y).sum()), float((pred & ~y).sum()), float((~pred & y).sum()), 0.0)["f1"]
            report[f"{name}_{label}_f1"] = f1
        print(f"{name:<10} boundary {b.weight:+.4f}·x {b.bias:+.4f} (obstacle when {b.rule}); training F1 "
              f"{report[name + '_before_f1']:.3f} with {old.source or 'the old boundary'} -> "
              f"{report[name + '_after_f1']:.3f}")
    out = Path(args.out) if args.out else Workspace.resolve(args.workspace).root / "obstacle-boundaries.json"
    if out.exists() and not args.force:
        raise MapreviewError(f"{out}: exists; pass --force to replace it")
    save_boundaries(out, fitted["gap"], fitted["dispersion"],
                    {"datasets": args.datasets, "frames": len(y), "obstacle_frames": int(y.sum()), "c": args.c,
                     "backends": cfg.backends.__dict__, **report})
    print(f"boundaries written to {out} (use with --boundaries)")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from backend.status import format_status, workspace_status

    ws = Workspace.resolve(args.workspace)
    status = workspace_status(ws)
    print(format_status(status))
    if args.json:
        Path(args.json).write_text(json.dumps(status, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--workspace", default=argparse.SUPPRESS, metavar="PATH",
                        help="workspace folder (default: $MAPREVIEW_WORKSPACE or ./mapreview-workspace)")
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    parser = argparse.ArgumentParser(prog="mapreview", parents=[common],
                                     description="Up-to-date indoor 3D maps from a robot drive.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def drive_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--frames", type=int, default=48, help="frames per version (default 48)")
        p.add_argument("--seed", type=int, default=7, help="seed of textures and camera wobble (default 7)")
        p.add_argument("--size", type=_size, default=(640, 480), metavar="WxH", help="image size (default 640x480)")
        p.add_argument("--layout", choices=("demo", "random"), default="demo",
                       help="demo: the fixed demo site (default); random: a floor plan, obstacles and remodel drawn "
                            "from --seed (site random-SEED; frames at the demo's spacing)")

    def view_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
        p.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080)")
        p.add_argument("--token", help="the access token browsers need (?token=... in the address); on any address "
                                       "but loopback one is generated and printed when neither this nor --users is given")
        p.add_argument("--users", metavar="FILE",
                       help="a TOML file of users, each name = \"TOKEN\" (or a [name] table with token and admin = "
                            "true): each signs with their own name and changes only their own annotations, an admin "
                            "any")

    def executor_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--executor", choices=("local", "ray"), default="local",
                       help="where per-frame work (depth, perceive) and whole drives' SfM run: local (this machine's "
                            "cores, the default) or ray (a Ray cluster; the workspace must be at the same path on "
                            "every node)")
        p.add_argument("--ray-address", metavar="ADDR",
                       help="ray: the cluster to join (auto: the one this machine is a node of; HOST:6379: its head); "
                            "default: a cluster of this machine alone, for this command")
        p.add_argument("--ray-cpus", type=int, metavar="N",
                       help="ray, a cluster of this machine alone: its CPUs (default: every core)")

    p = sub.add_parser("bench", parents=[common],
                       help="time every stage, from scratch, on the demo drive (and on real sequences): seconds per "
                            "frame, peak memory, threads, machine, package versions")
    drive_options(p)
    p.add_argument("--sequence", action="append", default=[], metavar="DIR",
                   help="also a sequence folder of frame-N.color.* (e.g. ../shared/data/7scenes-redkitchen); repeatable")
    p.add_argument("--limit", type=int, default=100, help="at most this many frames of each sequence (default 100)")
    p.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("demo", parents=[common], help="generate the demo site (two versions), ingest and process it")
    drive_options(p)
    executor_options(p)
    p.add_argument("--no-view", action="store_true", help="stop before serving the viewer")
    view_options(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("view", parents=[common], help="serve the browser viewer of the workspace's maps")
    p.add_argument("site", nargs="?", help="the site to open first (default: the first)")
    p.add_argument("version", nargs="?", help="the version to open first (default: the newest)")
    p.add_argument("--point-budget", type=int, default=1_000_000,
                   help="most points of a cloud sent to a browser (voxel-decimated; default 1000000)")
    view_options(p)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("generate-demo", parents=[common], help="write the synthetic demo drive with ground truth")
    p.add_argument("out", help="output folder (one sequence folder per version + site.json)")
    drive_options(p)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("ingest", parents=[common], help="frames of a video or image folder into SITE/VERSION")
    p.add_argument("site")
    p.add_argument("version")
    p.add_argument("path", help="a video file or a folder of images")
    p.add_argument("--fps", type=float, default=2.0,
                   help="target frame rate for videos and timestamped folders; 0 keeps every frame (default 2)")
    p.add_argument("--blur-ratio", type=float, default=0.35,
                   help="drop frames softer than this fraction of their neighbours' median sharpness; 0 keeps all")
    p.add_argument("--max-frames", type=int, default=None, help="keep at most this many frames")
    p.add_argument("--force", action="store_true", help="replace frames ingested before from another source")
    p.set_defaults(func=cmd_ingest)

    def pose_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--camera-height", type=float, metavar="M",
                       help="camera height above the floor for metric scale (0: unknown; a hand-held camera's "
                            "median height); default: the robot's 0.3 m when the cameras' height and angle stay steady "
                            "(eval: the demo drive's own, else unknown)")
        p.add_argument("--speed", type=float, metavar="M_S", help="robot speed for metric scale, with timestamps")
        p.add_argument("--scale-factor", type=float, metavar="F", help="metres per SfM unit (overrides the others)")
        p.add_argument("--intrinsics", type=_intrinsics, metavar="FX,FY,CX,CY",
                       help="known pinhole intrinsics in pixels (default: camera-intrinsics.txt beside the frames, "
                            "else self-calibrated)")
        p.add_argument("--refine-intrinsics", action="store_true",
                       help="refine the known intrinsics in bundle adjustment: for a K that is only near (a phone's "
                            "nominal K; 7-Scenes gives its depth camera's focal length, 585 px, for the colour frames, "
                            "whose SfM refines it to ~545 px)")
        p.add_argument("--mapper", choices=("incremental", "global"), default="incremental")
        p.add_argument("--matcher", choices=("auto", "sequential", "exhaustive"), default="auto")
        p.add_argument("--deterministic", action="store_true",
                       help="the same poses from the same frames on every run: SfM on one thread with a fixed seed "
                            "(slower; also MAPREVIEW_DETERMINISTIC=1)")

    def perception_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--preset", choices=("classical", "paper", "learned"), default="classical",
                       help="perception settings by name, stored with the run: classical (no weights, the default), "
                            "paper (the paper's rules where ours differ), learned (the shipped networks)")
        p.add_argument("--segmentation", choices=("felzenszwalb", "sam-onnx", "ade20k"),
                       help="overrides the preset's; ade20k: the shipped ADE20K network finds the floor")
        p.add_argument("--depth", choices=("geometric", "depth-anything-v2", "fastdepth"),
                       help="overrides the preset's; fastdepth: the shipped FastDepth network's metric depth")
        p.add_argument("--sam-encoder", metavar="ONNX", help="SAM-family image encoder (for --segmentation sam-onnx)")
        p.add_argument("--sam-decoder", metavar="ONNX", help="SAM-family prompt decoder (for --segmentation sam-onnx)")
        p.add_argument("--depth-model", default="depth-anything-v2-small", metavar="ONNX",
                       help="Depth Anything V2 file or known model name (for --depth depth-anything-v2)")
        p.add_argument("--boundaries", metavar="JSON", help="obstacle SVM boundaries from `mapreview train-obstacles` "
                                                            "(default: the paper's; process: the workspace's "
                                                            "obstacle-boundaries.json when there is one)")

    def depth_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--dense-depth", choices=("plane-sweep", "depth-anything-v2"), default="plane-sweep",
                       help="dense depth per frame: stereo between posed neighbours (default), or the Depth "
                            "Anything V2 model (--depth-model) fitted to the SfM points")
        p.add_argument("--depth-width", type=int, metavar="PX", help="width of the depth maps (default 320)")
        p.add_argument("--agreeing-views", type=int, metavar="N",
                       help="keep a stereo pixel only where N other frames' depth agrees with it, of the 8 "
                            "nearest suitable frames (default 1 of its 4 stereo neighbours; 2: more accurate, "
                            "less complete, see docs/RESULTS.md)")

    p = sub.add_parser("process", parents=[common], help="run the pipeline stages not yet done for SITE/VERSION")
    p.add_argument("site")
    p.add_argument("version", nargs="+", help="one or more versions (with --executor ray processed at once)")
    executor_options(p)
    pose_options(p)
    depth_options(p)
    perception_options(p)
    p.add_argument("--force", action="append", metavar="STAGE", help="re-run this stage even if done (repeatable)")
    p.add_argument("--until", metavar="STAGE", help="stop after this stage")
    p.set_defaults(func=cmd_process)

    p = sub.add_parser("export", parents=[common],
                       help="write the fused map of SITE/VERSION as GLB, PLY, LAS/LAZ, E57 or IFC, or its annotations as BCF")
    p.add_argument("site")
    p.add_argument("version")
    p.add_argument("--format", choices=("glb", "ply", "las", "laz", "e57", "ifc", "bcf"), required=True)
    p.add_argument("--bcf-version", choices=("2.1", "3.0"), default="2.1", help="BCF: the version written (default 2.1)")
    p.add_argument("--out", required=True, metavar="PATH",
                   help="the file to write (PLY: also PATH.points.ply; both: a PATH.json sidecar)")
    p.add_argument("--labels", metavar="LIST", help="only these labels, e.g. floor,wall (default: all)")
    p.add_argument("--max-faces", type=int, metavar="N", help="simplify the mesh to at most N faces (vertex "
                   "clustering; for tools that cannot take the full map; default: the full mesh; IFC: the objects' "
                   "triangles, 300000 by default)")
    p.add_argument("--max-points", type=int, metavar="N", help="LAS/LAZ/E57: decimate the point cloud to at most N "
                   "points (one per voxel; default: every point)")
    p.add_argument("--force", action="store_true", help="replace existing files")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("compare", parents=[common],
                       help="register SITE/B into SITE/A's frame and find what changed (added, removed, moved)")
    p.add_argument("site")
    p.add_argument("a", help="the reference version")
    p.add_argument("b", help="the version compared with it")
    p.add_argument("--force", action="store_true", help="compare again even when done")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("import-bcf", parents=[common], help="read a BCF file's topics as annotations of SITE/VERSION")
    p.add_argument("site")
    p.add_argument("version")
    p.add_argument("file", help="a .bcf / .bcfzip file (BCF 2.1 or 3.0)")
    p.set_defaults(func=cmd_import_bcf)

    p = sub.add_parser("frames", parents=[common], help="list the frames of SITE/VERSION (pose, points, reason)")
    p.add_argument("site")
    p.add_argument("version")
    p.add_argument("--unregistered", action="store_true", help="only frames that are not posed, with the reason")
    p.set_defaults(func=cmd_frames)

    p = sub.add_parser("eval", parents=[common], help="measure a stage against ground truth")
    p.add_argument("kind", choices=("poses", "floor", "freespace", "vp", "obstacles", "fusion", "changes"))
    p.add_argument("dataset", nargs="?", help="poses: a sequence folder (frame-N.color.*, frame-N.pose.txt, "
                                   "camera-intrinsics.txt); floor: images/ + masks/ [+ ignore_masks/]; vp: York Urban "
                                   "(ground_truth.json + images/); obstacles: a labelled image folder (labels.csv); "
                                   "fusion: a sequence folder with frame-N.depth.png; changes: a synthetic SITE of the "
                                   "workspace (demo, random-SEED), its first and last versions")
    p.add_argument("--stride", type=int, default=1, help="every Nth frame")
    p.add_argument("--limit", type=int, default=None, help="at most N frames (after the stride)")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    p.add_argument("--from-reviews", nargs=2, metavar=("SITE", "VERSION"),
                   help="obstacles: score single-image perception on a version's reviewed frames, each review "
                        "its label (a site's own benchmark, built by reviewing in the viewer)")
    p.add_argument("--self-calibrate", action="store_true",
                   help="poses, fusion: leave the sequence's camera-intrinsics.txt out and let SfM calibrate the "
                        "camera, as for a drive whose intrinsics are unknown")
    pose_options(p)
    depth_options(p)
    perception_options(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("train-obstacles", parents=[common],
                       help="refit the gap and dispersion SVM boundaries on labelled image folders")
    p.add_argument("datasets", nargs="+", help="labelled image folders (labels.csv: image,obstacle[,sparse])")
    p.add_argument("--c", type=float, default=1.0, help="soft-margin C of the linear SVMs (default 1)")
    p.add_argument("--out", metavar="JSON", help="where to write them (default: WORKSPACE/obstacle-boundaries.json)")
    p.add_argument("--force", action="store_true", help="replace an existing file")
    perception_options(p)
    p.set_defaults(func=cmd_train_obstacles)

    p = sub.add_parser("status", parents=[common], help="sites, versions, stages done, failures")
    p.add_argument("--json", metavar="PATH", help="also write the status as JSON")
    p.set_defaults(func=cmd_status)
    return parser


def _quiet_sigterm() -> None:
    """pycolmap installs glog's failure handler on import, and it answers SIGTERM with a stack
    dump ("*** SIGTERM received ..."). Restore the default action: SIGTERM ends the process at
    once and quietly (exit status 143). Nothing stored is harmed: every stage commits in one
    transaction, and worker processes die with their parent (:mod:`backend.workers`)."""
    import pycolmap  # noqa: F401 -- its handler must be in place before it is replaced

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def main(argv: list[str] | None = None) -> int:
    _quiet_sigterm()
    args = build_parser().parse_args(argv)
    args.workspace = getattr(args, "workspace", None)
    args.debug = getattr(args, "debug", False)
    try:
        executor = getattr(args, "executor", "local")
        if executor == "local" and (getattr(args, "ray_address", None) or getattr(args, "ray_cpus", None)):
            raise MapreviewError("--ray-address and --ray-cpus are for --executor ray")
        from backend.workers import Executor, use_executor

        # Every command sets its own (main runs many commands in one process in the tests).
        use_executor(Executor(executor, getattr(args, "ray_address", None), getattr(args, "ray_cpus", None)))
        return args.func(args)
    except (MapreviewError, PerceptionError) as exc:
        if args.debug:
            traceback.print_exc()
        print(f"error: {exc}", file=sys.stderr)
        if exc.__cause__ is not None and not args.debug:
            print("(run with --debug for the traceback)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; what was committed before is kept", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader left (`mapreview frames ... | head`): stop quietly
        # Python flushes stdout again at exit; point it at /dev/null so that flush cannot fail.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, as a shell reports it
    except OSError as exc:  # the machine's refusal (a full or read-only disk, no permission): named, no traceback
        if args.debug:
            traceback.print_exc()
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
