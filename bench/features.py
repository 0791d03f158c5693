"""Benchmark `cache-features` on this CPU: pipeline frames/s vs the backbone's raw forward rate.

    python bench/features.py                      # default backbone, 96 frames of 128 px, batch 16
    python bench/features.py --frames 48 --backbone tiny

Builds a stand-in demos artifact (2 tasks, photographs cropped at moving offsets, stored
bottom-up as LIBERO does) in a temporary store, runs the stage once and prints the metrics the
stage records: frames/s of the whole run (read, decode, preprocess, forward, compress, write),
the raw forward frames/s measured in the same run, their ratio (goal >= 0.9), and the seconds
per 10,000 frames. The converted DINOv2 checkpoint is reused from --weights-store if given.
"""

from __future__ import annotations

import savla_cli  # noqa: F401  (first: it pins numpy's BLAS kernels, savla_cli/infra/blas.py)

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def stand_in_demos(store, folder: Path, frames: int, size: int = 128):
    import cv2
    import matplotlib.cbook as cbook
    import matplotlib.image as mimage

    from savla_cli.formats.demos import LiberoFileWriter
    from savla_cli.formats.orientation import bottom_up
    from stages import import_demos

    photo = mimage.imread(cbook.get_sample_data("grace_hopper.jpg", asfileobj=False))
    photo = cv2.resize(photo, (2 * size, 2 * size), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(0)
    per_demo = max(1, frames // 4)
    files = []
    for task, lang in enumerate(
        ["pick up the alphabet soup and place it in the basket", "pick up the ketchup and place it in the basket"]
    ):
        info = {"problem_name": "bench", "language_instruction": lang}
        path = folder / f"task{task}_demo.hdf5"
        with LiberoFileWriter(
            path,
            env_name="bench",
            problem_info=info,
            bddl_file_name=f"bench/task{task}.bddl",
            bddl_file_content="",
            env_args={},
        ) as w:
            for d in range(2):
                off = rng.integers(0, size, (per_demo, 2))
                imgs = bottom_up(np.stack([photo[y : y + size, x : x + size] for y, x in off]))
                wrist = np.ascontiguousarray(imgs[:, :, ::-1])
                obs = {
                    "agentview_rgb": np.ascontiguousarray(imgs),
                    "eye_in_hand_rgb": wrist,
                    "ee_pos": rng.normal(size=(per_demo, 3)),
                    "ee_ori": rng.normal(size=(per_demo, 3)),
                    "ee_states": rng.normal(size=(per_demo, 6)),
                    "gripper_states": rng.normal(size=(per_demo, 2)),
                    "joint_states": rng.normal(size=(per_demo, 7)),
                }
                w.add_demo(
                    f"demo_{d}",
                    obs=obs,
                    actions=rng.uniform(-1, 1, (per_demo, 7)),
                    states=rng.normal(size=(per_demo, 10)),
                )
        files.append(path)
    return import_demos.run(store, files)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default="default")
    ap.add_argument("--frames", type=int, default=96)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bench-batches", type=int, default=2, help="batches timed for the raw forward rate")
    ap.add_argument("--weights-store", type=Path, default=None, help="store holding the converted DINOv2")
    args = ap.parse_args()

    from savla_cli.infra.store import Store
    from stages import cache_features

    with tempfile.TemporaryDirectory() as tmp:
        store = Store(args.weights_store or Path(tmp) / "data")
        folder = Path(tmp) / "official"
        folder.mkdir()
        demos = stand_in_demos(store, folder, args.frames)
        art = cache_features.run(
            store,
            demos,
            backbone=args.backbone,
            c_ws=[0, 0, 0.9],
            batch_size=args.batch_size,
            threads=args.threads,
            bench_batches=args.bench_batches,
            force=True,
            progress=False,
        )
        m = art.metrics
        keys = (
            "frames",
            "seconds",
            "frames_per_s",
            "raw_frames_per_s",
            "throughput_ratio",
            "raw_bench_frames_per_s",
            "throughput_ratio_vs_bench",
            "s_per_10k_frames",
            "batch_size",
            "threads",
            "tokens_per_frame",
            "dim",
            "token_dtype",
        )
        print(json.dumps({k: m.get(k) for k in keys}, indent=2))
        size = sum(f["size"] for f in art.manifest["files"])
        print(f"artifact {size / 1e6:.1f} MB for {m['frames']} frames ({size / m['frames'] / 1e3:.0f} kB/frame)")


if __name__ == "__main__":
    main()
