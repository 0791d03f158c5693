"""Running eval episodes: the policy from a head artifact, one episode with its phase profile, an
env per task, in one process or in `--workers` processes.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from savla_cli.report import stats
from savla_cli.infra import ui
from savla_cli.sim.env import scene_seed
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import Artifact, Store
from savla_cli.infra.threads import default_threads
from savla_cli.infra.timing import PhaseTimer
from savla_cli.rollout.episodes import Episode, NOOP
from savla_cli.rollout.records import _read_jsonl


WRIST = "robot0_eye_in_hand"


PHASES = ("physics", "reset", "rendering", "canonicalizer", "backbone", "head")  # + "other" (stages/evaluate.py)


def head_folder(head_art: Artifact, checkpoint: int | None) -> Path:
    """The folder of the head to run: the artifact's final head, or one of its checkpoints."""
    if checkpoint is None:
        return head_art.path
    folder = head_art.path / "checkpoints" / f"step_{checkpoint:07d}"
    if not (folder / "head.json").is_file():
        have = sorted(int(p.name[5:]) for p in (head_art.path / "checkpoints").glob("step_*"))
        raise UserError(
            f"--checkpoint: the head {head_art.id[:12]} has no checkpoint at step {checkpoint}; it has {have}"
        )
    return folder


def build_policy(
    store: Store,
    head_art: Artifact,
    canon_mode: str,
    canon_art: Artifact | None,
    checkpoint: int | None = None,
    *,
    device=None,
    dtype=None,
    treatment: str = "none",
):
    """The Policy of `savla_cli.policy.closed_loop` from a fit-head artifact (and a fit-canon artifact), with the
    head, backbone and canonicalizer on `device` in `dtype` (None: cpu, float32: today's path), and
    the wedge `treatment` (`savla_cli.policy.treatments`). The head's metadata does not record its
    features' backbone dtype: the backbone is built in `dtype`."""
    from savla_cli.backbones import get_backbone
    from savla_cli.policy.heads_io import load_head
    from savla_cli.policy.closed_loop import Policy

    head, meta, norm = load_head(head_folder(head_art, checkpoint))
    bb = meta["backbone"]
    backbone = get_backbone(bb["name"], store=store, **bb.get("options", {}))  # Policy places it
    canonicalizer = None
    if canon_mode == "learned" and canon_art is not None:
        from savla_cli.canon.scorer import load

        canonicalizer, _ = load(canon_art.path)
    return Policy(
        head,
        meta["head"],
        backbone,
        norm,
        canonicalizer=canonicalizer,
        canon_mode=canon_mode,
        device=device,
        dtype=dtype,
        treatment=treatment,
    ), meta


def run_episodes(
    store: Store,
    head_id: str,
    canon_id: str | None,
    params: dict,
    episodes: list[Episode],
    out_jsonl: Path,
    video_dir: Path | None,
    video_keys: set,
    progress=None,
) -> None:
    """Run `episodes` in order, appending one JSON line per finished episode to out_jsonl."""
    if not episodes:
        return
    import torch

    from savla_cli.canon.homography import PlaneCamera
    from savla_cli.sim import make_env
    from savla_cli.sim.rotation import RotatedScene

    torch.set_num_threads(int(params.get("threads") or default_threads()))  # a worker's share, or the free cores
    head_art = store.get(head_id)
    canon_art = store.get(canon_id) if canon_id else None
    device, dtype = params.get("device", "cpu"), params.get("dtype", "float32")
    default = device == "cpu" and dtype == "float32"  # today's path: nothing is moved or cast
    policy, meta = build_policy(
        store,
        head_art,
        params["canon_mode"],
        canon_art,
        params.get("checkpoint"),
        device=None if default else device,
        dtype=None if default else dtype,
        treatment=params.get("treatment", "none"),
    )
    size = int(meta["image_size"])
    for task, eps in itertools.groupby(episodes, key=lambda e: e.task):  # one env per run of one task's episodes
        with make_env(params["suite"], task, image_size=size, render=True) as env:
            camera = PlaneCamera.from_geometry(env.camera_geometry())  # canonical: before any orbit
            policy.bind_task(env.instruction, camera, env.c_ws)
            for ep in eps:
                video = (
                    video_dir / f"{_video_name(ep)}.mp4" if video_dir is not None and _key(ep) in video_keys else None
                )
                rec = run_one(env, policy, ep, params, RotatedScene, video)
                with open(out_jsonl, "a") as f:
                    f.write(json.dumps(rec) + "\n")
                if progress is not None:
                    progress(rec)


def _key(ep: Episode) -> str:
    return stats.episode_key(asdict(ep))


def _video_name(ep: Episode) -> str:
    return f"task{ep.task}_angle{ep.angle:+g}_seed{ep.seed}_init{ep.init}"


def run_one(env, policy, ep: Episode, params: dict, RotatedScene, video: Path | None) -> dict:
    """One episode -> its record, with `phases_s`: its wall time split into PHASES (stages/evaluate.py)."""
    import torch

    t0 = time.time()
    timer = PhaseTimer()
    with timer("reset"):
        scene = RotatedScene(env, ep.angle, oracle_view=params["canon_mode"] == "oracle-view")
        obs = scene.reset(ep.init, seed=scene_seed(params["suite"], ep.task, ep.init))
    executed = hashlib.sha256()
    with timer("physics"):
        for _ in range(params["wait_steps"]):
            obs, _, _, _ = scene.step(NOOP)
    gen = torch.Generator().manual_seed(ep.noise_seed())
    queue: list[np.ndarray] = []
    thetas, frames = [], []
    success, steps = False, 0
    while steps < params["max_steps"]:
        render_now = not queue or video is not None
        if render_now:
            with timer("rendering"):
                tp, wr = scene.render(), env.render(WRIST)
            if video is not None:
                frames.append(np.concatenate([tp, wr], 1))
        if not queue:
            chunk, info = policy.act(tp, wr, obs.state, math.radians(ep.angle), gen, timer=timer)
            thetas.append(info["theta_hat"])
            queue = list(chunk[: params["n_exec"]])
        action = np.asarray(queue.pop(0), dtype=np.float64)
        executed.update(action.tobytes())
        with timer("physics"):
            obs, _, done, _ = scene.step(action)
        steps += 1
        if done:
            success = True
            break
    if video is not None and frames:
        from savla_cli.formats.video import write_video as write_mp4  # H.264 yuv420p: plays everywhere

        write_mp4(video, frames, fps=20)  # LIBERO's control rate
    th = np.degrees(np.asarray(thetas)) if thetas else np.zeros(0)
    return {
        **asdict(ep),
        "success": success,
        "steps": steps,
        "queries": len(thetas),
        "theta_true_deg": ep.angle,
        "theta_hat_deg_first": float(th[0]) if len(th) else None,
        "theta_hat_deg_mean": float(th.mean()) if len(th) else None,
        "theta_abs_err_deg_mean": float(np.abs(th - ep.angle).mean()) if len(th) else None,
        "actions_sha256": executed.hexdigest(),
        "wall_s": round(time.time() - t0, 3),
        "phases_s": timer.split(PHASES),
    }


def _worker(args) -> None:
    root, head_id, canon_id, params, episodes, out_jsonl, video_dir, video_keys = args
    os.environ["LP_NUM_THREADS"] = str(params["threads"])  # llvmpipe too, before this process renders
    run_episodes(
        Store(root),
        head_id,
        canon_id,
        params,
        [Episode(**e) for e in episodes],
        Path(out_jsonl),
        Path(video_dir) if video_dir else None,
        set(video_keys),
    )


def _run_all(store, head, canon, params, todo, out, video_dir, video_keys, workers, n_done, n_total) -> None:
    counts = {"ok": 0, "n": 0}
    with ui.progress("eval") as bar:
        tid = bar.add_task("episodes", total=n_total, completed=n_done, info="")

        def progress(rec):
            counts["n"] += 1
            counts["ok"] += rec["success"]
            bar.update(tid, advance=1, info=f"success {counts['ok']}/{counts['n']}")

        if workers <= 1 or len(todo) <= 1:
            run_episodes(
                store, head.id, canon.id if canon else None, params, todo, out, video_dir, video_keys, progress
            )
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        threads = max(1, default_threads() // workers)  # the free cores, shared out
        chunks = [todo[j::workers] for j in range(workers)]
        parts = [out.with_name(f"episodes.part{j}.jsonl") for j in range(workers)]
        stale = [p for p in parts if p.exists()]
        if stale:  # fold_parts ran first, so a part here is not this run's: never append to it
            raise RuntimeError(f"eval: stale worker part files {[p.name for p in stale]}")
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            futs = [
                ex.submit(
                    _worker,
                    (
                        str(store.root),
                        head.id,
                        canon.id if canon else None,
                        dict(params, threads=threads),
                        [asdict(e) for e in c],
                        str(p),
                        str(video_dir) if video_dir else None,
                        sorted(video_keys),
                    ),
                )
                for c, p in zip(chunks, parts)
                if c
            ]
            for f in as_completed(futs):
                f.result()
        for p in parts:  # the caller folds them into `out` (fold_parts)
            if p.exists():
                for rec in _read_jsonl(p):
                    progress(rec)
