"""The pose stage under many SfM seeds: deterministic SfM (one thread, seeded) makes each run
repeatable, so the seeds sample what unseeded runs meet by chance, and a change can be compared
seed by seed.

    .venv/bin/mapreview generate-demo /tmp/g48s --frames 48 --size 320x240
    .venv/bin/python benchmarks/pose_seeds.py /tmp/g48s/v1 --limit 24 --seeds 12 36

Prints, for the sequence's own intrinsics and self-calibrated: per seed, frames registered and
the ATE after Sim(3) (cm); then how many runs posed every frame and the worst ATE.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from backend.evaluate import eval_poses
from backend.pose import PoseConfig
from reconstruction.sfm import SfmConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", type=Path)
    ap.add_argument("--limit", type=int, default=24)
    ap.add_argument("--seeds", type=int, nargs=2, default=(0, 12), metavar=("FIRST", "END"))
    args = ap.parse_args()
    for self_calibrate in (False, True):
        rows = []
        for seed in range(*args.seeds):
            cfg = PoseConfig(sfm=SfmConfig(seed=seed, deterministic=True))
            r = eval_poses(args.sequence, cfg, limit=args.limit, self_calibrate=self_calibrate)
            rows.append((seed, r["registered"], r["frames"], r["ate_rmse_m"] * 100))
        name = "self-calibrated" if self_calibrate else "given K"
        print(f"{name}: " + " ".join(f"{s}:{n}/{a:.2f}" for s, n, _, a in rows))
        full = sum(n == f for _, n, f, _ in rows)
        print(f"  every frame posed in {full} of {len(rows)} runs; worst ATE {max(a for *_, a in rows):.2f} cm")


if __name__ == "__main__":
    main()
