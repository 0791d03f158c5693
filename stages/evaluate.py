"""`eval`: closed-loop LIBERO episodes under virtual scene rotations (paper Sec. V-C).

Protocol (the community's, ANCHORS.md): LIBERO's fixed init states (savla's demos never use
them, see `stages/collect.py`), 10 no-op wait steps with the gripper open, the per-suite step
limit, success = the env's own `done`; a chunk of T_p actions is predicted and the first
`n_exec` executed. Every angle sees the same init states (a paired comparison), episode e of an
angle uses init state e, and the policy's noise is seeded per (seed, task, angle, init), so an
episode's result does not depend on sharding or worker count.

Output artifact: episodes.jsonl (one line per episode), metrics.json (success per angle and per
task with Wilson 95 % intervals, the paper's angle means), success_vs_angle.png, videos/*.mp4.
Only query steps render (plus every step of the few video episodes).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from savla_cli import stats, ui
from savla_cli.plots import plot_success
from savla_cli.errors import UserError
from savla_cli.store import Artifact, BuildContext, Store

STAGE = "eval"
VERSION = 1
KIND = "eval"
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
WAIT_STEPS = 10
NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])
WRIST = "robot0_eye_in_hand"


@dataclass(frozen=True)
class Episode:
    task: int
    angle: float
    seed: int
    init: int

    def noise_seed(self) -> int:
        key = f"{self.seed}|{self.task}|{self.angle:g}|{self.init}".encode()
        return int.from_bytes(hashlib.sha256(key).digest()[:8], "little") >> 1


def plan(tasks: list[int], angles: list[float], seeds: list[int], episodes_per_angle: int) -> list[Episode]:
    """All episodes, grouped by task (one env per task), then angle, seed and init state."""
    return [Episode(t, float(a), s, i) for t in tasks for a in angles for s in seeds
            for i in range(episodes_per_angle)]


def parse_shard(spec: str | None) -> tuple[int, int]:
    if not spec:
        return 0, 1
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise UserError(f"--shard: '{spec}' must be i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise UserError(f"--shard: '{spec}' needs 0 <= i < n")
    return i, n


def shard(episodes: list[Episode], i: int, n: int) -> list[Episode]:
    """Episode k goes to shard k mod n: deterministic, balanced over tasks and angles."""
    return episodes[i::n]


# ---------------------------------------------------------------------------------- running

def head_folder(head_art: Artifact, checkpoint: int | None) -> Path:
    """The folder of the head to run: the artifact's final head, or one of its checkpoints."""
    if checkpoint is None:
        return head_art.path
    folder = head_art.path / "checkpoints" / f"step_{checkpoint:07d}"
    if not (folder / "head.json").is_file():
        have = sorted(int(p.name[5:]) for p in (head_art.path / "checkpoints").glob("step_*"))
        raise UserError(f"--checkpoint: the head {head_art.id[:12]} has no checkpoint at step {checkpoint}; "
                        f"it has {have}")
    return folder


def build_policy(store: Store, head_art: Artifact, canon_mode: str, canon_art: Artifact | None,
                 checkpoint: int | None = None):
    """The Policy of `savla_cli.policy` from a fit-head artifact (and a fit-canon artifact)."""
    from savla_cli.backbones import get_backbone
    from savla_cli.heads_io import load_head
    from savla_cli.policy import Policy

    head, meta, norm = load_head(head_folder(head_art, checkpoint))
    bb = meta["backbone"]
    backbone = get_backbone(bb["name"], store=store, **bb.get("options", {}))
    canonicalizer = None
    if canon_mode == "learned" and canon_art is not None:
        from savla_cli.canon.scorer import load

        canonicalizer, _ = load(canon_art.path)
    return Policy(head, meta["head"], backbone, norm, canonicalizer=canonicalizer, canon_mode=canon_mode), meta


def default_threads() -> int:
    """torch threads of one eval process: $OMP_NUM_THREADS if set, else one per core. Set it to 1
    when other jobs share the cores: a 2-thread torch process beside another busy process ran
    episodes ~10x slower here (its threads wait on each other at every small op)."""
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    return int(env) if env.isdigit() and int(env) > 0 else max(1, os.cpu_count() or 1)


def run_episodes(store: Store, head_id: str, canon_id: str | None, params: dict, episodes: list[Episode],
                 out_jsonl: Path, video_dir: Path | None, video_keys: set, progress=None) -> None:
    """Run `episodes` in order, appending one JSON line per finished episode to out_jsonl."""
    import torch

    from savla_cli.canon.geometry import PlaneCamera
    from savla_cli.sim import make_env
    from savla_cli.sim.rotation import RotatedScene

    torch.set_num_threads(int(params.get("threads") or default_threads()))
    head_art = store.get(head_id)
    canon_art = store.get(canon_id) if canon_id else None
    policy, meta = build_policy(store, head_art, params["canon_mode"], canon_art, params.get("checkpoint"))
    size = int(meta["image_size"])
    env = None
    current = None
    for ep in episodes:
        if ep.task != current:
            if env is not None:
                env.close()
            env = make_env(params["suite"], ep.task, image_size=size, render=True)
            current = ep.task
            camera = PlaneCamera.from_geometry(env.camera_geometry())  # canonical: before any orbit
            policy.bind_task(env.instruction, camera, env.c_ws)
        rec = run_one(env, policy, ep, params, RotatedScene,
                      video_dir / f"{_video_name(ep)}.mp4" if video_dir is not None and _key(ep) in video_keys else None)
        with open(out_jsonl, "a") as f:
            f.write(json.dumps(rec) + "\n")
        if progress is not None:
            progress(rec)
    if env is not None:
        env.close()


def _key(ep: Episode) -> str:
    return f"{ep.task}|{ep.angle:g}|{ep.seed}|{ep.init}"


def _video_name(ep: Episode) -> str:
    return f"task{ep.task}_angle{ep.angle:+g}_seed{ep.seed}_init{ep.init}"


def run_one(env, policy, ep: Episode, params: dict, RotatedScene, video: Path | None) -> dict:
    import torch

    t0 = time.time()
    scene = RotatedScene(env, ep.angle, oracle_view=params["canon_mode"] == "oracle-view")
    obs = scene.reset(ep.init)
    for _ in range(params["wait_steps"]):
        obs, _, _, _ = scene.step(NOOP)
    gen = torch.Generator().manual_seed(ep.noise_seed())
    queue: list[np.ndarray] = []
    thetas, frames = [], []
    success, steps = False, 0
    while steps < params["max_steps"]:
        render_now = not queue or video is not None
        if render_now:
            tp, wr = scene.render(), env.render(WRIST)
            if video is not None:
                frames.append(np.concatenate([tp, wr], 1))
        if not queue:
            chunk, info = policy.act(tp, wr, obs.state, math.radians(ep.angle), gen)
            thetas.append(info["theta_hat"])
            queue = list(chunk[: params["n_exec"]])
        obs, _, done, _ = scene.step(queue.pop(0))
        steps += 1
        if done:
            success = True
            break
    if video is not None and frames:
        write_video(video, frames)
    th = np.degrees(np.asarray(thetas)) if thetas else np.zeros(0)
    return {**asdict(ep), "success": success, "steps": steps, "queries": len(thetas),
            "theta_true_deg": ep.angle, "theta_hat_deg_first": float(th[0]) if len(th) else None,
            "theta_hat_deg_mean": float(th.mean()) if len(th) else None,
            "theta_abs_err_deg_mean": float(np.abs(th - ep.angle).mean()) if len(th) else None,
            "wall_s": round(time.time() - t0, 3)}


def write_video(path: Path, frames: list[np.ndarray], fps: int = 20) -> None:
    """MP4 of upright RGB frames (third-person | wrist side by side), via a temporary name."""
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()
    os.replace(tmp, path)


def _worker(args) -> None:
    root, head_id, canon_id, params, episodes, out_jsonl, video_dir, video_keys = args
    run_episodes(Store(root), head_id, canon_id, params, [Episode(**e) for e in episodes], Path(out_jsonl),
                 Path(video_dir) if video_dir else None, set(video_keys))


# ---------------------------------------------------------------------------------- the stage

def run(store: Store, head: Artifact, *, suite: str, tasks: list[int], rotations: list[float],
        episodes_per_angle: int = 10, seeds: list[int] = (0,), canon_mode: str = "learned",
        canon: Artifact | None = None, n_exec: int = 8, max_steps: int | None = None,
        wait_steps: int = WAIT_STEPS, videos: int = 0, workers: int = 1, shard_spec: str | None = None,
        checkpoint: int | None = None, name: str | None = None, force: bool = False) -> Artifact:
    from savla_cli.policy import CANON_MODES
    from savla_cli.sim.env import SUITES, num_tasks

    if suite not in SUITES:
        raise UserError(f"--suite: unknown suite '{suite}'; choose one of {', '.join(SUITES)}")
    if canon_mode not in CANON_MODES:
        raise UserError(f"--canon-mode: '{canon_mode}' is not one of {', '.join(CANON_MODES)}")
    n = num_tasks(suite)
    bad = [t for t in tasks if not 0 <= t < n]
    if bad:
        raise UserError(f"--tasks: {bad} out of range for {suite} (0-{n - 1})")
    if not 1 <= episodes_per_angle <= 50:
        raise UserError("--episodes-per-angle: must be in 1-50 (LIBERO has 50 fixed init states per task)")
    meta = json.loads((head_folder(head, checkpoint) / "head.json").read_text())
    horizon = int(meta["config"]["horizon"])
    if not 1 <= n_exec <= horizon:
        raise UserError(f"--n-exec: {n_exec} must be in 1-{horizon} (the head's chunk length)")
    if canon_mode == "learned" and canon is None and meta.get("canon"):
        canon = store.get(meta["canon"])
    if canon_mode == "learned" and canon is None:
        raise UserError("--canon-mode learned needs a canonicalizer: pass --canon REF (a fit-canon artifact), "
                        "or use --canon-mode none / oracle-angle / oracle-view")
    if canon_mode != "learned":
        canon = None
    i, k = parse_shard(shard_spec)
    steps = int(max_steps or MAX_STEPS[suite])
    params = {"suite": suite, "tasks": list(tasks), "rotations": [float(a) for a in rotations],
              "episodes_per_angle": episodes_per_angle, "seeds": list(seeds), "canon_mode": canon_mode,
              "n_exec": n_exec, "max_steps": steps, "wait_steps": wait_steps, "videos": videos,
              "shard": [i, k]}
    if checkpoint is not None:  # only when given, so ids of final-head evals stay as they were
        params["checkpoint"] = int(checkpoint)
    episodes = shard(plan(list(tasks), params["rotations"], list(seeds), episodes_per_angle), i, k)
    video_keys = {_key(e) for e in episodes[:videos]}
    inputs = {"head": head, **({"canon": canon} if canon else {})}

    def work(tmp: Path, ctx: BuildContext) -> dict:
        out = tmp / "episodes.jsonl"
        done = _read_jsonl(out) if out.exists() else []
        done_keys = {_key(Episode(r["task"], r["angle"], r["seed"], r["init"])) for r in done}
        todo = [e for e in episodes if _key(e) not in done_keys]
        if done:
            ui.log(f"resuming: {len(done)} of {len(episodes)} episodes already done")
        started = time.time()
        _run_all(store, head, canon, params, todo, out, tmp / "videos" if videos else None, video_keys, workers,
                 len(done), len(episodes))
        wall = time.time() - started
        records = _read_jsonl(out)
        order = {_key(e): j for j, e in enumerate(episodes)}
        records.sort(key=lambda r: order[_key(Episode(r["task"], r["angle"], r["seed"], r["init"]))])
        tmp_sorted = tmp / ".episodes.sorted"
        tmp_sorted.write_text("".join(json.dumps(r) + "\n" for r in records))
        os.replace(tmp_sorted, out)
        metrics = stats.summarize(records)
        errs = [r["theta_abs_err_deg_mean"] for r in records if r["theta_abs_err_deg_mean"] is not None]
        metrics.update({
            "head": meta["head"], "canon_mode": canon_mode, "suite": suite,
            "theta_abs_err_deg_mean": float(np.mean(errs)) if errs else None,
            "wall_s_this_run": round(wall, 2), "episodes_this_run": len(todo),
            "episodes_per_hour": round(3600 * len(todo) / wall, 1) if todo and wall > 0 else None,
            "mean_steps": float(np.mean([r["steps"] for r in records])) if records else None,
        })
        plot_success(tmp / "success_vs_angle.png", {f"{meta['head']} ({canon_mode})": metrics})
        return metrics

    return store.build(STAGE, version=VERSION, kind=KIND, params=params, inputs=inputs, work=work, name=name,
                       force=force, resumable=True)


def _run_all(store, head, canon, params, todo, out, video_dir, video_keys, workers, n_done, n_total) -> None:
    counts = {"ok": 0, "n": 0}
    with ui.progress("eval") as bar:
        tid = bar.add_task("episodes", total=n_total, completed=n_done, info="")

        def progress(rec):
            counts["n"] += 1
            counts["ok"] += rec["success"]
            bar.update(tid, advance=1, info=f"success {counts['ok']}/{counts['n']}")

        if workers <= 1 or len(todo) <= 1:
            run_episodes(store, head.id, canon.id if canon else None, params, todo, out, video_dir, video_keys,
                         progress)
            return
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        threads = max(1, (os.cpu_count() or 1) // workers)
        chunks = [todo[j::workers] for j in range(workers)]
        parts = [out.with_name(f"episodes.part{j}.jsonl") for j in range(workers)]
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(_worker, (str(store.root), head.id, canon.id if canon else None,
                                        dict(params, threads=threads), [asdict(e) for e in c], str(p),
                                        str(video_dir) if video_dir else None, sorted(video_keys)))
                    for c, p in zip(chunks, parts) if c]
            for f in as_completed(futs):
                f.result()
        with open(out, "a") as f:
            for p in parts:
                if p.exists():
                    for rec in _read_jsonl(p):
                        progress(rec)
                        f.write(json.dumps(rec) + "\n")
                    p.unlink()


def _read_jsonl(path: Path) -> list[dict]:
    out = []
    for line in Path(path).read_text().splitlines():
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by an interruption: the episode reruns
    return out
