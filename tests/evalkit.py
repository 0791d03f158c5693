"""Tiny real artifacts for the eval and report tests, built without the simulator: demos in the
official layout, two random canonicalizers, features (raw and through canonicalizer A) with the
tiny backbone, and tiny heads of both kinds trained on each (2 steps, a checkpoint at step 1).
Also `fake_eval`: an eval artifact in eval's layout with hand-made episode records, for report
tests that would otherwise need hours of closed-loop episodes."""

from __future__ import annotations

import json

from conftest import cli_result, make_official_file, plane_camera

C_WS = [0.0, 0.0, 0.9]
TINY = {
    "depth": 1,
    "c0": 16,
    "c1": 16,
    "heads": 2,
    "horizon": 4,
    "ffn_mult": 1.0,
    "groot_heads": 2,
    "groot_head_dim": 8,
    "groot_mlp_hidden": 16,
    "groot_future_tokens": 2,
}


# The tiny head and a 5-step eval at 0° as CLI flags, for the tests that go through `savla`.
TINY_HEAD_FLAGS = ["--preset", "cpu", "--depth", "1", "--c0", "16", "--c1", "16", "--heads", "2", "--horizon", "4"]
TINY_EVAL_FLAGS = [
    *("--suite", "libero_spatial", "--tasks", "0", "--rotations", "0"),
    *("--episodes-per-angle", "1", "--max-steps", "5", "--n-exec", "4"),
]


def random_canon(store, cam, seed: int, name: str):
    import torch

    from savla_cli.canon import Canonicalizer
    from savla_cli.canon.scorer import save

    torch.manual_seed(seed)
    model = Canonicalizer()
    return store.build(
        "fit-canon",
        version=1,
        kind="canon",
        params={"test": seed},
        inputs={},
        work=lambda tmp, ctx: save(model, tmp, {"agentview": cam}),
        name=name,
    )


def build_kit(store, folder) -> dict:
    """Names in `store`: canon-a, canon-b, feats-raw, feats-a, and heads {savla,groot}-{raw,a}."""
    from stages import cache_features, fit_head, import_demos

    folder.mkdir(parents=True, exist_ok=True)
    demos = import_demos.run(store, [make_official_file(folder / "a_demo.hdf5", demos=2, steps=6, size=32, seed=1)])
    cam = plane_camera()
    geometry = [{"c_ws": C_WS, "camera": cam.to_dict()}]
    kit = {"canon-a": random_canon(store, cam, 0, "canon-a"), "canon-b": random_canon(store, cam, 1, "canon-b")}
    kw = dict(backbone="tiny", geometry=geometry, rows_per_part=8, batch_size=4, progress=False, bench_batches=1)
    kit["feats-raw"] = cache_features.run(store, demos, name="feats-raw", **kw)
    kit["feats-a"] = cache_features.run(store, demos, canon=kit["canon-a"], name="feats-a", **kw)
    tc = fit_head.TrainConfig(steps=2, batch=4, checkpoints=[1], log_every=1, save_every=1)
    for kind in ("savla", "groot"):
        for fe in ("raw", "a"):
            kit[f"{kind}-{fe}"] = fit_head.run(
                store, kit[f"feats-{fe}"], head=kind, config=TINY, train_config=tc, progress=False, name=f"{kind}-{fe}"
            )
    return kit


def fake_eval(
    store,
    head,
    *,
    tasks=(0,),
    angles=(0.0, 30.0),
    inits=(0, 1),
    seeds=(0,),
    shard=(0, 1),
    checkpoint=None,
    canon_mode="none",
    canon=None,
    successes=None,
    frontend=None,
    name=None,
    tag=None,
):
    """An eval artifact of `head` in eval's layout (params as `stages.evaluate.prepare` makes them,
    episodes.jsonl, metrics.json) whose episodes succeed where `successes(record)` says."""
    from savla_cli.report import stats
    from stages.evaluate import VERSION, plan, shard as take_shard

    inits = list(inits)
    params = {
        "suite": "libero_spatial",
        "tasks": list(tasks),
        "rotations": [float(a) for a in angles],
        "episodes_per_angle": len(inits),
        "seeds": list(seeds),
        "canon_mode": canon_mode,
        "n_exec": 4,
        "max_steps": 15,
        "wait_steps": 10,
        "videos": 0,
        "shard": list(shard),
    }
    if checkpoint is not None:
        params["checkpoint"] = checkpoint
    if inits != list(range(len(inits))):
        params["init_states"] = inits
    if tag is not None:  # a distinct artifact for another set of outcomes
        params["test_tag"] = tag
    episodes = take_shard(plan(list(tasks), params["rotations"], list(seeds), inits), *shard)
    records = []
    for e in episodes:
        r = {
            "task": e.task,
            "angle": e.angle,
            "seed": e.seed,
            "init": e.init,
            "steps": 15,
            "queries": 4,
            "theta_abs_err_deg_mean": None,
        }
        r["success"] = bool(successes(r)) if successes else False
        records.append(r)

    def work(tmp, ctx):
        (tmp / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
        m = stats.summarize(records)
        m.update({"head": head.params["head"], "canon_mode": canon_mode, "suite": "libero_spatial"})
        if frontend:
            m["frontend"] = frontend
        return m

    inputs = {"head": head, **({"canon": canon} if canon else {})}
    return store.build("eval", version=VERSION, kind="eval", params=params, inputs=inputs, work=work, name=name)


def records_of(art) -> list[dict]:
    return [json.loads(x) for x in (art.path / "episodes.jsonl").read_text().splitlines() if x.strip()]


def kit_in(root):
    """(store, kit) built under `root` (a module-scoped tmp folder)."""
    from savla_cli.infra.store import Store

    store = Store(root / "data")
    return store, build_kit(store, root / "official")


def run_cli(args, capsys):
    """Run `savla ARGS` in-process; (exit code, stdout, stderr), whether it exits or returns."""
    return cli_result(args, capsys)
