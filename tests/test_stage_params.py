"""Every stage's hashed params (what its artifact id hashes, with the stage, its format version and
its input ids) for a few argument sets, pinned to the literal dicts the stages made before their
knobs became one `Options` dataclass per stage: a change that moves one of them would change
artifact ids, so that old artifacts stop being cache hits. The params are captured at
`store.build` (nothing is built): each stage runs its own checks and resolution first, and no
simulator episode, rendering or training runs. Values that other modules own (a backbone's own
params, CanonConfig's dict) are taken from those modules. Then, per stage, `Options.params` gives
the same dicts without a store, and a bad value raises the one-line UserError naming its flag."""

from __future__ import annotations

import json

import pytest

from conftest import make_official_file, plane_camera
from savla_cli.infra.errors import UserError
from savla_cli.infra.store import sha256_file
from stages import cache_features, collect, evaluate, fit_canon, fit_head, import_demos, report, rerender, subset

from evalkit import C_WS, TINY  # the tiny head config and scene origin the test stages share


class Captured(Exception):
    def __init__(self, stage, version, params, inputs):
        super().__init__(stage)
        self.stage, self.version, self.params, self.inputs = stage, version, params, inputs


def _capture(stage, *, version, kind, params, inputs, work, **_):
    raise Captured(stage, version, json.loads(json.dumps(params)), sorted(inputs))


def built(store, monkeypatch, fn, *args, **kw) -> Captured:
    """What `fn(store, *args, **kw)` hands to store.build (stage, version, params as JSON, input names)."""
    with monkeypatch.context() as m:
        m.setattr(store, "build", _capture)
        with pytest.raises(Captured) as e:
            fn(store, *args, **kw)
    return e.value


def fake_head(store, kind: str = "savla", horizon: int = 4):
    """A fit-head artifact with just what eval's prepare reads: head.json, and a checkpoint at step 1."""
    meta = {"head": kind, "config": {"horizon": horizon}, "image_size": 32}

    def work(tmp, ctx):
        for d in (tmp, tmp / "checkpoints" / "step_0000001"):
            d.mkdir(parents=True, exist_ok=True)
            (d / "head.json").write_text(json.dumps(meta))
        return {}

    return store.build(
        "fit-head", version=1, kind="head", params={"head": kind, "test": "stage-params"}, inputs={}, work=work
    )


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    from evalkit import random_canon
    from savla_cli.infra.store import Store

    root = tmp_path_factory.mktemp("stage-params")
    store = Store(root / "data")
    (root / "official").mkdir()
    files = [
        make_official_file(root / "official" / "b_demo.hdf5", demos=2, steps=6, size=32, seed=1),
        make_official_file(
            root / "official" / "a_demo.hdf5",
            demos=3,
            steps=5,
            size=32,
            seed=2,
            language="pick up the ketchup and place it in the basket",
        ),
    ]
    demos = import_demos.run(store, files[:1])
    geometry = [{"c_ws": C_WS, "camera": plane_camera(32, C_WS).to_dict()}]
    feats = cache_features.run(
        store, demos, backbone="tiny", geometry=geometry, rows_per_part=8, batch_size=4, progress=False, bench_batches=1
    )
    return {
        "store": store,
        "files": files,
        "demos": demos,
        "geometry": geometry,
        "feats": feats,
        "canon": random_canon(store, plane_camera(), 0, "canon-a"),
        "head": fake_head(store),
    }


# ------------------------------------------------------------------ collect

COLLECT = [
    (
        dict(suite="libero_object", tasks=[3], demos_per_task=1),
        {
            "suite": "libero_object",
            "tasks": [3],
            "demos_per_task": 1,
            "seed": 0,
            "image_size": 128,
            "layout_radius": 0.03,
            "max_attempts_per_demo": 3.0,
            "expert": "pick-place-v2",
        },
    ),
    (
        dict(
            suite="libero_object",
            tasks=[3, 0],
            demos_per_task=5,
            seed=7,
            image_size=32,
            radius=0.05,
            max_attempts_per_demo=2.5,
            workers=2,
        ),  # workers: not hashed
        {
            "suite": "libero_object",
            "tasks": [3, 0],
            "demos_per_task": 5,
            "seed": 7,
            "image_size": 32,
            "layout_radius": 0.05,
            "max_attempts_per_demo": 2.5,
            "expert": "pick-place-v2",
        },
    ),
]


@pytest.mark.parametrize("kw,want", COLLECT)
def test_collect_params(kit, monkeypatch, kw, want):
    c = built(kit["store"], monkeypatch, collect.run, **kw)
    assert (c.stage, c.version, c.params, c.inputs) == ("collect", 2, want, [])


# ------------------------------------------------------------------ rerender

RERENDER = [
    (dict(rotations=[-30, 0, 30.0]), {"rotations_deg": [-30.0, 0.0, 30.0], "camera": "agentview"}),
    (
        dict(rotations=[0.0, 20.0], random_deg=30, seed=3),  # random_deg: rotations are ignored
        {"rotations_deg": [], "random_deg": 30.0, "seed": 3, "camera": "agentview"},
    ),
]


@pytest.mark.parametrize("kw,want", RERENDER)
def test_rerender_params(kit, monkeypatch, kw, want):
    c = built(kit["store"], monkeypatch, rerender.run, kit["demos"], **kw)
    assert (c.stage, c.version, c.params, c.inputs) == ("rerender", 1, want, ["demos"])


# ------------------------------------------------------------------ subset

SUBSET = [
    (dict(fraction=0.1), {"fraction": 0.1, "seed": 0}),
    (dict(fraction=0.25, seed=2), {"fraction": 0.25, "seed": 2}),
    (dict(fraction=1), {"fraction": 1, "seed": 0}),
]


@pytest.mark.parametrize("kw,want", SUBSET)
def test_subset_params(kit, monkeypatch, kw, want):
    c = built(kit["store"], monkeypatch, subset.run, kit["demos"], **kw)
    assert (c.stage, c.version, c.params, c.inputs) == ("subset", 1, want, ["demos"])


# ------------------------------------------------------------------ import-demos (HDF5 files)


def test_import_demos_params(kit, monkeypatch):
    files = kit["files"]
    c = built(kit["store"], monkeypatch, import_demos.run, files)  # b, a: sorted by file name
    want = {
        "files": [
            {"name": "a_demo.hdf5", "sha256": sha256_file(files[1])},
            {"name": "b_demo.hdf5", "sha256": sha256_file(files[0])},
        ]
    }
    assert (c.stage, c.version, c.params, c.inputs) == ("import-demos", 2, want, [])


# ------------------------------------------------------------------ cache-features


def _tiny_params():
    from savla_cli.backbones import get_backbone

    return get_backbone("tiny").params


def _features_want(**extra) -> dict:
    return {
        "backbone": "tiny",
        "token_dtype": "float16",
        "geometry": [{"c_ws": C_WS, "camera": "CAMERA"}],
        "augment_warped": 0,
        "augment_deg": None,
        "seed": None,
        "rows_per_part": 512,
        **extra,
    }


FEATURES = [
    (dict(), _features_want()),
    (
        dict(
            token_dtype="float32",
            batch_size=3,
            rows_per_part=8,
            augment_warped=2,
            augment_deg=20.0,
            seed=5,
            threads=1,
            bench_batches=0,
            progress=False,
        ),  # batch_size, threads, bench_batches, progress: not hashed
        _features_want(token_dtype="float32", rows_per_part=8, augment_warped=2, augment_deg=20.0, seed=5),
    ),
    (
        dict(seed=5, augment_deg=10.0),  # seed and angle range only count with augmented copies
        _features_want(),
    ),
]


def _features_check(kit, params: dict, want: dict) -> None:
    cam = kit["geometry"][0]["camera"]
    want = dict(want, backbone_params=_tiny_params(), geometry=[dict(g, camera=cam) for g in want["geometry"]])
    assert params == json.loads(json.dumps(want))


@pytest.mark.parametrize("kw,want", FEATURES)
def test_cache_features_params(kit, monkeypatch, kw, want):
    c = built(
        kit["store"], monkeypatch, cache_features.run, kit["demos"], backbone="tiny", geometry=kit["geometry"], **kw
    )
    assert (c.stage, c.version, c.inputs) == ("cache-features", 1, ["demos"])
    _features_check(kit, c.params, want)
    c = built(
        kit["store"],
        monkeypatch,
        cache_features.run,
        kit["demos"],
        backbone="tiny",
        geometry=kit["geometry"],
        canon=kit["canon"],
        **kw,
    )
    assert c.inputs == ["canon", "demos"]
    _features_check(kit, c.params, want)


def test_cache_features_recipe_params(kit):
    """The consistent recipe adds its two keys; the paper recipe has neither (checked on Options,
    whose params the stage hashes: a consistent run needs a rerender artifact)."""
    geo = kit["geometry"]
    paper = cache_features.Options(backbone="tiny").params(_tiny_params(), geo)
    _features_check(kit, paper, _features_want())
    for angle in ("estimated", "true"):
        p = cache_features.Options(backbone="tiny", recipe="consistent", consistent_angle=angle).params(
            _tiny_params(), geo
        )
        _features_check(kit, p, _features_want(recipe="consistent", consistent_angle=angle))


# ------------------------------------------------------------------ fit-canon


def _canon_config(**kw) -> dict:
    from savla_cli.canon.scorer import CanonConfig

    return CanonConfig(**kw).to_dict()


CANON = [
    (
        dict(),
        {"max_frames": 4000, "n_cal": 12, "n_eval": 3, "cal_deg": 30.0, "eval_task": ["libero_object", 0], "seed": 0},
        ["demos"],
    ),
    (
        dict(config_kw=dict(steps=5, batch=4, image_size=32), max_frames=10, n_cal=2, n_eval=1, cal_deg=60, seed=3),
        {"max_frames": 10, "n_cal": 2, "n_eval": 1, "cal_deg": 60.0, "eval_task": ["libero_object", 0], "seed": 3},
        ["demos"],
    ),
    (
        dict(rendered=True, rendered_frac=0.25),
        {
            "max_frames": 4000,
            "n_cal": 12,
            "n_eval": 3,
            "cal_deg": 30.0,
            "eval_task": ["libero_object", 0],
            "seed": 0,
            "rendered_frac": 0.25,
        },
        ["demos", "rendered"],
    ),
    (
        dict(rendered_frac=0.25),  # rendered_frac counts only with --rendered
        {"max_frames": 4000, "n_cal": 12, "n_eval": 3, "cal_deg": 30.0, "eval_task": ["libero_object", 0], "seed": 0},
        ["demos"],
    ),
]


def _canon_kw(kit, kw: dict) -> tuple[dict, dict]:
    from savla_cli.canon.scorer import CanonConfig

    kw = dict(kw)
    ckw = kw.pop("config_kw", None)
    if ckw is not None:
        kw["config"] = CanonConfig(**ckw)
    if kw.pop("rendered", False):
        kw["rendered"] = kit["demos"]  # any artifact: only its id enters before the build
    return kw, ckw or {}


@pytest.mark.parametrize("kw,want,inputs", CANON)
def test_fit_canon_params(kit, monkeypatch, kw, want, inputs):
    kw, ckw = _canon_kw(kit, kw)
    c = built(kit["store"], monkeypatch, fit_canon.run, kit["demos"], **kw)
    assert (c.stage, c.version, c.inputs) == ("fit-canon", 5, inputs)
    assert c.params == {"config": _canon_config(**ckw), **want}


# ------------------------------------------------------------------ fit-head

_HEAD_CFG = {
    "c0": 16,
    "c1": 16,
    "cond_dim": 16,
    "depth": 1,
    "ffn_mult": 1.0,
    "groot_dropout": 0.2,
    "groot_future_tokens": 2,
    "groot_head_dim": 8,
    "groot_heads": 2,
    "groot_mlp_hidden": 16,
    "groot_vl_head_dim": 64,
    "groot_vl_layers": 1,
    "heads": 2,
    "horizon": 4,
    "norm_eps": 1e-06,
    "steps": 4,
    "tau_alpha": 1.5,
    "tau_dist": "beta",
    "tau_s": 0.999,
    "time_scale": 1000.0,
}  # cond_dim: tiny's
_HEAD_CONFIGS = {
    "SAVLA": dict(_HEAD_CFG, groot_head_dim=4),  # matched totals (the default) set groot's width
    "GROOT-TRUNK": dict(_HEAD_CFG, groot_head_dim=7),
    "GROOT-UNMATCHED": _HEAD_CFG,
}
_TRAIN = {
    "steps": 2,
    "batch": 4,
    "lr": 0.0001,
    "weight_decay": 1e-05,
    "betas": [0.95, 0.999],
    "warmup": 0.05,
    "seed": 0,
    "checkpoints": [1],
    "log_every": 1,
    "save_every": 1,
}
HEAD = [
    (dict(head="savla"), {"head": "savla", "config": "SAVLA", "train": _TRAIN, "world_size": 1}),
    (
        dict(
            head="groot",
            match_budget="trunk",
            state_frame="canonical",
            action_norm="rms",
            device="cpu",
            train=dict(steps=10, checkpoints=[5, 1, 5], lr=3e-3, seed=2, val_frac=0.2, val_every=5),
        ),
        {
            "head": "groot",
            "config": "GROOT-TRUNK",
            "train": dict(
                _TRAIN,
                steps=10,
                checkpoints=[1, 5],
                lr=0.003,
                seed=2,
                val_frac=0.2,
                val_every=5,
                val_frames=256,
                val_seed=0,
            ),
            "world_size": 1,
            "state_frame": "canonical",
            "action_norm": "rms",
        },
    ),
    (
        dict(head="groot", match_budget=False, action_norm="minmax", extra_config={"match_scope": "trunk"}),
        {"head": "groot", "config": "GROOT-UNMATCHED", "train": _TRAIN, "world_size": 1},
    ),
    (
        dict(head="groot", extra_config={"match_scope": "trunk"}),  # a preset's scope, used as match_budget=True
        {"head": "groot", "config": "GROOT-TRUNK", "train": _TRAIN, "world_size": 1},
    ),
]


def _head_kw(kw: dict) -> dict:
    kw = dict(kw)
    train = dict(steps=2, batch=4, checkpoints=[1], log_every=1, save_every=1)
    train.update(kw.pop("train", {}))
    kw["train_config"] = fit_head.TrainConfig(**train)
    kw["config"] = {**TINY, **kw.pop("extra_config", {})}
    return kw


@pytest.mark.parametrize("kw,want", HEAD)
def test_fit_head_params(kit, monkeypatch, kw, want):
    c = built(kit["store"], monkeypatch, fit_head.run, kit["feats"], progress=False, **_head_kw(kw))
    assert (c.stage, c.version, c.inputs) == ("fit-head", 1, ["features"])
    assert c.params == dict(want, config=_HEAD_CONFIGS[want["config"]])


# ------------------------------------------------------------------ eval

_EVAL_BASE = {
    "suite": "libero_object",
    "tasks": [0, 1],
    "rotations": [-30.0, 0.0, 30.0],
    "episodes_per_angle": 10,
    "seeds": [0],
    "canon_mode": "learned",
    "n_exec": 2,
    "max_steps": 280,
    "wait_steps": 10,
    "videos": 0,
    "shard": [0, 1],
}
EVAL = [
    (dict(suite="libero_object", tasks=[0, 1], rotations=[-30, 0, 30], n_exec=2), True, _EVAL_BASE, ["canon", "head"]),
    (
        dict(
            suite="libero_spatial",
            tasks=[2],
            rotations=[0.0, 15.0],
            canon_mode="none",
            checkpoint=1,
            init_states=[49, 40, 41],
            seeds=[1, 0],
            n_exec=4,
            max_steps=50,
            videos=2,
            shard_spec="1/3",
            workers=2,
            allow_frontend_mismatch=True,
        ),  # workers and allow_frontend_mismatch: not hashed
        False,
        {
            "suite": "libero_spatial",
            "tasks": [2],
            "rotations": [0.0, 15.0],
            "episodes_per_angle": 3,
            "seeds": [1, 0],
            "canon_mode": "none",
            "n_exec": 4,
            "max_steps": 50,
            "wait_steps": 10,
            "videos": 2,
            "shard": [1, 3],
            "checkpoint": 1,
            "init_states": [40, 41, 49],
        },
        ["head"],
    ),
    (
        dict(
            suite="libero_goal",
            tasks=[4],
            rotations=[45.0],
            episodes_per_angle=None,
            init_states=[2, 0, 1],
            canon_mode="oracle-angle",
            wait_steps=3,
        ),  # init states 0..n-1 are the default episodes
        False,
        {
            "suite": "libero_goal",
            "tasks": [4],
            "rotations": [45.0],
            "episodes_per_angle": 3,
            "seeds": [0],
            "canon_mode": "oracle-angle",
            "n_exec": 4,
            "max_steps": 300,
            "wait_steps": 3,
            "videos": 0,
            "shard": [0, 1],
        },
        ["head"],
    ),
    (
        dict(suite="libero_10", tasks=[0], rotations=[0.0], episodes_per_angle=2, canon_mode="oracle-view", n_exec=3),
        False,
        {
            "suite": "libero_10",
            "tasks": [0],
            "rotations": [0.0],
            "episodes_per_angle": 2,
            "seeds": [0],
            "canon_mode": "oracle-view",
            "n_exec": 3,
            "max_steps": 520,
            "wait_steps": 10,
            "videos": 0,
            "shard": [0, 1],
        },
        ["head"],
    ),
]


@pytest.mark.parametrize("kw,with_canon,want,inputs", EVAL)
def test_eval_params(kit, monkeypatch, kw, with_canon, want, inputs):
    kw = dict(kw)
    kw.setdefault("n_exec", 4)
    if with_canon:
        kw["canon"] = kit["canon"]
    c = built(kit["store"], monkeypatch, evaluate.run, kit["head"], **kw)
    assert (c.stage, c.version, c.params, c.inputs) == ("eval", 1, want, inputs)
    kw.pop("workers", None)
    assert evaluate.prepare(kit["store"], kit["head"], **kw).params == want


# ------------------------------------------------------------------ report


def test_report_params(kit, monkeypatch):
    from evalkit import fake_eval

    store, head = kit["store"], kit["head"]
    a, b = (fake_eval(store, head, tag=t) for t in ("a", "b"))
    s = fake_eval(store, head, tag="s", inits=(40, 41), checkpoint=1)
    c = built(store, monkeypatch, report.run, [b, a])
    assert (c.stage, c.version, c.params, c.inputs) == (
        "report",
        9,
        {"evals": sorted([a.id, b.id])},
        ["eval0", "eval1"],
    )
    c = built(store, monkeypatch, report.run, [a], screening=[s])
    assert (c.params, c.inputs) == ({"evals": [a.id], "screening": [s.id]}, ["eval0", "screen0"])


# ------------------------------------------------------------------ Options: the same params, no store


def test_options_params_are_the_stages_params(kit):
    for kw, want in COLLECT:
        assert collect.Options(**kw).params() == want
    for kw, want in RERENDER:
        assert rerender.Options(**kw).params() == want
    for kw, want in SUBSET:
        assert subset.Options(**kw).params() == want
    files = [{"name": "a_demo.hdf5", "sha256": "0" * 64}]
    assert import_demos.Options().params(files) == {"files": files}
    for kw, want in FEATURES:
        _features_check(
            kit, cache_features.Options(backbone="tiny", **kw).params(_tiny_params(), kit["geometry"]), want
        )
    for kw, want, _ in CANON:
        kw, ckw = _canon_kw(kit, kw)
        rendered = kw.pop("rendered", None) is not None
        assert fit_canon.Options(**kw).params(("libero_object", 0), rendered) == {
            "config": _canon_config(**ckw),
            **want,
        }
    for kw, want in HEAD:
        opts = fit_head.Options(**_head_kw(kw))
        got = json.loads(json.dumps(opts.params(opts.head_config(16), 1)))  # as hashed: tuples are lists
        assert got == dict(want, config=_HEAD_CONFIGS[want["config"]])
    for kw, _, want, _ in EVAL:
        assert evaluate.Options(**{"n_exec": 4, **kw}).params() == want
    assert report.Options().params(["b", "a"], []) == {"evals": ["a", "b"]}
    assert report.Options().params(["a"], ["s"]) == {"evals": ["a"], "screening": ["s"]}


def test_options_or_knobs_not_both(kit):
    with pytest.raises(TypeError, match="either an Options or keyword knobs"):
        subset.run(kit["store"], kit["demos"], subset.Options(fraction=0.5), seed=1)
    with pytest.raises(TypeError, match="either an Options or keyword knobs"):
        evaluate.prepare(
            kit["store"], kit["head"], evaluate.Options(suite="libero_spatial", tasks=[0], rotations=[0.0]), n_exec=2
        )


# ------------------------------------------------------------------ Options: a bad value is the one-line error

BAD = [
    (collect.Options, dict(suite="libero_object", tasks=[3], demos_per_task=0), "--demos-per-task"),
    (collect.Options, dict(suite="libero_object", tasks=[3], demos_per_task=1, workers=0), "--workers"),
    (
        collect.Options,
        dict(suite="libero_goal", tasks=[12], demos_per_task=1),
        "--tasks: task index 12 is out of range",
    ),
    (collect.Options, dict(suite="libero_nope", tasks=[0], demos_per_task=1), "--suite: unknown suite"),
    (rerender.Options, dict(rotations=[], random_deg=0.0), "--random-deg"),
    (subset.Options, dict(fraction=1.5), "--fraction"),
    (subset.Options, dict(fraction=float("nan")), "--fraction"),
    (import_demos.LeRobotOptions, dict(orientation="sideways"), "--orientation"),
    (cache_features.Options, dict(token_dtype="float8"), "--dtype"),
    (cache_features.Options, dict(recipe="nope"), "--recipe"),
    (fit_canon.Options, dict(n_cal=0), "--n-cal"),
    (fit_canon.Options, dict(cal_deg=0.0), "--cal-deg"),
    (fit_canon.Options, dict(rendered_frac=1.5), "--rendered-frac"),
    (fit_head.Options, dict(head="nope"), "--head"),
    (fit_head.Options, dict(head="savla", state_frame="canonical"), "--state-frame"),
    (fit_head.Options, dict(head="savla", action_norm="minmax"), "--action-norm"),
    (fit_head.Options, dict(match_budget="nope"), "--match-scope"),
    (fit_head.Options, dict(train_config=fit_head.TrainConfig(lr=0.0)), "--lr"),
    (fit_head.Options, dict(train_config=fit_head.TrainConfig(steps=5, checkpoints=[9])), "--checkpoints"),
    (fit_head.Options, dict(config={"heads": 3}), "--heads"),
    (evaluate.Options, dict(suite="libero_nope", tasks=[0], rotations=[0.0]), "--suite"),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[10], rotations=[0.0]), "--tasks"),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[0], rotations=[200.0]), "--rotations"),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[0], rotations=[0.0], canon_mode="x"), "--canon-mode"),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[0], rotations=[0.0], init_states=[3, 3]), "--init-states"),
    (
        evaluate.Options,
        dict(suite="libero_spatial", tasks=[0], rotations=[0.0], episodes_per_angle=51),
        "--episodes-per-angle",
    ),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[0], rotations=[0.0], max_steps=0), "--max-steps"),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[0], rotations=[0.0], n_exec=0), "--n-exec"),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[0], rotations=[0.0], workers=0), "--workers"),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[0], rotations=[0.0], videos=-1), "--videos"),
    (evaluate.Options, dict(suite="libero_spatial", tasks=[0], rotations=[0.0], shard_spec="3/2"), "--shard"),
]


@pytest.mark.parametrize("cls,kw,flag", BAD, ids=[f"{c.__module__}.{c.__name__}:{f}" for c, _, f in BAD])
def test_options_refuse_a_bad_value_naming_its_flag(cls, kw, flag):
    with pytest.raises(UserError) as e:
        cls(**kw)
    msg = e.value.message
    assert flag in msg and "\n" not in msg, msg


def test_stages_without_value_knobs_check_their_inputs(kit):
    """report and import-demos (HDF5) have no knob that can be bad: their one-line errors are about
    their inputs, raised by run."""
    with pytest.raises(UserError, match="report: give at least one eval"):
        report.run(kit["store"], [])
    with pytest.raises(UserError, match="import-demos: give at least one"):
        import_demos.run(kit["store"], [])
    with pytest.raises(UserError, match="--orientation .* drop them for HDF5 files"):
        import_demos.run(kit["store"], kit["files"][:1], lerobot=import_demos.LeRobotOptions(suite="libero_object"))
