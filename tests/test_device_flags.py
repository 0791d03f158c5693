"""`--device` and `--dtype` on every stage that runs a network (cache-features, fit-canon, fit-head,
eval), through the CLI: `--device cpu` is today's run (the same artifact id as no flag: the device
is not hashed), `--dtype bfloat16` is another artifact (it changes outputs) that runs on the CPU,
and `--device cuda` on a machine without CUDA is the one-line error naming --device, exit 2,
before any artifact is read. Tiny settings; no simulator (fit-canon renders a synthetic plane,
eval's ids are read where the stage hands them to the store) except the one slow eval run."""

from __future__ import annotations

import json
import math

import pytest
import torch

from conftest import make_official_file, plane_camera
from savla_cli.cli import main
from savla_cli.infra.store import Store, artifact_id

from evalkit import (
    C_WS,
    TINY,
    TINY_EVAL_FLAGS,
    TINY_HEAD_FLAGS,
)  # the tiny head config and scene origin the test stages share

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
HEAD = [*TINY_HEAD_FLAGS, "--steps", "2", "--batch", "4", "--val-frac", "0"]
CANON = ["--steps", "2", "--batch", "2", "--image-size", "16", "--max-frames", "8", "--n-cal", "2", "--n-eval", "1"]


def cli(args, capsys, root) -> tuple[int, str, str]:
    """Run `savla ARGS --data-dir ROOT` in-process: (exit code, stdout, stderr)."""
    code = 0
    try:
        main([*args, "--data-dir", str(root)])
    except SystemExit as e:
        code = e.code or 0
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def ok(args, capsys, root) -> str:
    code, out, err = cli(args, capsys, root)
    assert code == 0, out + err
    return out


def one_line_error(args, capsys, root) -> str:
    code, _, err = cli(args, capsys, root)
    assert code == 2 and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    return err.strip()


@pytest.fixture(scope="module")
def kit(tmp_path_factory):
    """A store with tiny demos, raw tiny-backbone features and a tiny GR00T-style head on them."""
    from stages import cache_features, fit_head, import_demos

    root = tmp_path_factory.mktemp("device-flags")
    store = Store(root / "data")
    (root / "official").mkdir()
    demos = import_demos.run(
        store, [make_official_file(root / "official" / "a_demo.hdf5", demos=2, steps=6, size=32, seed=1)], name="demos"
    )
    geometry = [{"c_ws": C_WS, "camera": plane_camera(32, C_WS).to_dict()}]
    feats = cache_features.run(
        store,
        demos,
        backbone="tiny",
        geometry=geometry,
        rows_per_part=8,
        batch_size=4,
        progress=False,
        bench_batches=1,
        name="feats",
    )
    tc = fit_head.TrainConfig(steps=2, batch=4, checkpoints=[1], log_every=1, save_every=1)
    head = fit_head.run(
        store,
        feats,
        head="groot",
        train_config=tc,
        progress=False,
        name="head",
        config=dict(TINY),
    )
    return {"root": root, "store": store, "demos": demos, "feats": feats, "head": head}


def _art(store: Store, name: str):
    return store.resolve(name)


# ------------------------------------------------------------------ cache-features (backbone)

FEATURES = ["cache-features", "--demos", "demos", "--backbone", "tiny", "--c-ws", "0,0,0.9", "--batch-size", "4"]


def test_cache_features_device_and_dtype(kit, capsys):
    store, root = kit["store"], kit["store"].root
    ok([*FEATURES, "--name", "f-none"], capsys, root)
    out = ok([*FEATURES, "--device", "cpu", "--dtype", "float32", "--name", "f-cpu"], capsys, root)
    base = _art(store, "f-none")
    assert _art(store, "f-cpu").id == base.id and "cache hit" in out
    assert base.metrics["device"] == "cpu" and base.metrics["dtype"] == "float32"
    assert "dtype" not in base.params["backbone_params"]
    ok([*FEATURES, "--dtype", "bfloat16", "--name", "f-bf16"], capsys, root)
    half = _art(store, "f-bf16")
    assert half.id != base.id and half.params["backbone_params"]["dtype"] == "bfloat16"
    assert half.metrics["dtype"] == "bfloat16" and half.metrics["device"] == "cpu"
    assert half.metrics["frames"] == base.metrics["frames"]
    ok([*FEATURES, "--token-dtype", "float32", "--name", "f-tok32"], capsys, root)  # the stored precision
    assert _art(store, "f-tok32").params["token_dtype"] == "float32"


# ------------------------------------------------------------------ fit-canon (the scorer)


@pytest.fixture(scope="module")
def canon_kit(tmp_path_factory):
    from test_canon import _tiny_demos, look_at_camera

    root = tmp_path_factory.mktemp("device-flags-canon")
    store = Store(root / "data")
    cam = look_at_camera(size=32)
    demos = _tiny_demos(store, root, cam)
    return {"store": store, "cam": cam, "demos": demos}


def test_fit_canon_device_and_dtype(canon_kit, capsys, monkeypatch):
    from stages import fit_canon
    from test_canon import SyntheticViews

    store, cam = canon_kit["store"], canon_kit["cam"]
    monkeypatch.setattr(fit_canon, "SimViews", lambda suite, task, size: SyntheticViews(cam))  # no simulator
    args = ["fit-canon", "--demos", canon_kit["demos"].id, *CANON]
    ok([*args, "--name", "c-none"], capsys, store.root)
    out = ok([*args, "--device", "cpu", "--name", "c-cpu"], capsys, store.root)
    base = _art(store, "c-none")
    assert _art(store, "c-cpu").id == base.id and "cache hit" in out
    assert base.metrics["device"] == "cpu" and base.metrics["dtype"] == "float32" and "dtype" not in base.params
    ok([*args, "--dtype", "bfloat16", "--name", "c-bf16"], capsys, store.root)
    half = _art(store, "c-bf16")
    assert half.id != base.id and half.params["dtype"] == "bfloat16" and half.metrics["dtype"] == "bfloat16"
    assert math.isfinite(half.metrics["loss_last"]) and math.isfinite(half.metrics["gain"])
    from savla_cli.canon.scorer import load

    model, _ = load(half.path)  # saved as float32 CPU weights, whatever it trained in
    assert all(p.dtype == torch.float32 and p.device.type == "cpu" for p in model.parameters())


# ------------------------------------------------------------------ fit-head


def test_fit_head_device_and_dtype(kit, capsys):
    store, root = kit["store"], kit["store"].root
    args = ["fit-head", "--features", "feats", "--head", "savla", *HEAD]
    ok([*args, "--name", "h-none"], capsys, root)  # no --device: cuda if available (auto), here cpu
    out = ok([*args, "--device", "cpu", "--name", "h-cpu"], capsys, root)
    base = _art(store, "h-none")
    assert _art(store, "h-cpu").id == base.id and "cache hit" in out
    assert base.metrics["device"] == "cpu" and base.metrics["dtype"] == "float32" and "dtype" not in base.params
    ok([*args, "--dtype", "bfloat16", "--name", "h-bf16"], capsys, root)
    half = _art(store, "h-bf16")
    assert half.id != base.id and half.params["dtype"] == "bfloat16"
    assert half.metrics["dtype"] == "bfloat16" and half.metrics["device"] == "cpu"
    assert math.isfinite(half.metrics["final_loss"])
    ok([*args, "--dtype", "bf16", "--name", "h-bf16-alias"], capsys, root)  # the alias is the same run
    assert _art(store, "h-bf16-alias").id == half.id
    out = ok([*args, "--device", "cuda", "--dtype", "nope", "--dry-run"], capsys, root)  # trains nothing
    assert "trainable parameters" in out


@pytest.mark.slow  # inductor's code generation: about a minute
def test_fit_head_compile_is_another_artifact_whose_losses_follow_eager(kit, capsys, monkeypatch):
    """--compile runs the training forward pass through torch.compile: a hashed knob (its numbers
    differ from eager ones at round-off), the same losses step for step to 1e-4, recorded in the
    metrics; with torchrun's WORLD_SIZE > 1 it is refused in one line."""
    store, root = kit["store"], kit["store"].root
    args = ["fit-head", "--features", "feats", "--head", "savla", *HEAD]
    ok([*args, "--name", "c-eager"], capsys, root)
    ok([*args, "--compile", "--name", "c-comp"], capsys, root)
    eager, comp = _art(store, "c-eager"), _art(store, "c-comp")
    assert comp.id != eager.id and comp.params["compile"] is True and "compile" not in eager.params
    assert comp.metrics["compiled"] is True and eager.metrics["compiled"] is False
    la, lb = eager.metrics["loss_curve"], comp.metrics["loss_curve"]
    assert len(la) == len(lb) > 0
    for (sa, a), (sb, b) in zip(la, lb):
        assert sa == sb and abs(a - b) <= 1e-4 * max(1.0, abs(a))
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert "--compile" in one_line_error([*args, "--compile"], capsys, root)


# ------------------------------------------------------------------ eval (backbone, canonicalizer, head)

EVAL = ["eval", "--head", "head", *TINY_EVAL_FLAGS, "--canon-mode", "none"]


class Captured(Exception):
    def __init__(self, aid: str, params: dict):
        super().__init__(aid)
        self.aid, self.params = aid, params


def _eval_id(args, capsys, root, monkeypatch) -> Captured:
    """The id and params eval hands to the store (nothing runs: no simulator)."""

    def build(self, stage, *, version, kind, params, inputs, work, simulator_dependent=False, **_):
        from savla_cli.infra.provenance import simulator_versions

        sim = simulator_versions() if simulator_dependent else None  # as Store.build hashes it
        raise Captured(
            artifact_id(stage, version, params, {n: a.id for n, a in inputs.items()}, sim),
            json.loads(json.dumps(params)),
        )

    with monkeypatch.context() as m:
        m.setattr(Store, "build", build)
        with pytest.raises(Captured) as e:
            main([*args, "--data-dir", str(root)])
    capsys.readouterr()
    return e.value


def test_eval_device_and_dtype_ids(kit, capsys, monkeypatch):
    root = kit["store"].root
    base = _eval_id(EVAL, capsys, root, monkeypatch)
    assert "dtype" not in base.params and "device" not in base.params
    assert _eval_id([*EVAL, "--device", "cpu", "--dtype", "float32"], capsys, root, monkeypatch).aid == base.aid
    half = _eval_id([*EVAL, "--dtype", "bfloat16"], capsys, root, monkeypatch)
    assert half.aid != base.aid and half.params == dict(base.params, dtype="bfloat16")


def test_eval_policy_runs_in_bfloat16_on_cpu(kit):
    """The policy eval builds (head, backbone; no simulator) acts in bfloat16 on the CPU, close to
    float32, and float32 with device cpu is today's policy bit for bit."""
    import numpy as np

    from savla_cli.rollout.runner import build_policy

    store, head = kit["store"], kit["head"]
    cam = plane_camera(32, C_WS)
    rng = np.random.default_rng(0)
    tp, wr = (rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(2))
    state = rng.normal(size=8)
    chunks = {}
    for key, kw in (("today", {}), ("cpu", dict(device="cpu", dtype="float32")), ("bf16", dict(dtype="bfloat16"))):
        policy, _ = build_policy(store, head, "none", None, **kw)
        policy.bind_task("pick up the alphabet soup and place it in the basket", cam, np.array(C_WS))
        chunk, _ = policy.act(tp, wr, state, 0.0, torch.Generator().manual_seed(0))
        chunks[key] = np.asarray(chunk)
    assert np.array_equal(chunks["today"], chunks["cpu"])
    assert np.isfinite(chunks["bf16"]).all() and chunks["bf16"].shape == chunks["today"].shape
    assert np.allclose(chunks["bf16"], chunks["today"], atol=0.25)  # bfloat16 round-off through a tiny head


@pytest.mark.slow
def test_eval_runs_in_bfloat16_on_cpu(kit, capsys):
    """One real LIBERO-Spatial episode (5 steps) with --dtype bfloat16: recorded, another id."""
    store, root = kit["store"], kit["store"].root
    ok([*EVAL, "--dtype", "bfloat16", "--name", "e-bf16"], capsys, root)
    half = _art(store, "e-bf16")
    assert half.params["dtype"] == "bfloat16"
    assert half.metrics["dtype"] == "bfloat16" and half.metrics["device"] == "cpu" and half.metrics["episodes"] == 1


# ------------------------------------------------------------------ errors: one line, exit 2, before any work

ERRORS = {
    "cache-features": FEATURES,
    "fit-canon": ["fit-canon", "--demos", "absent", *CANON],
    "fit-head": ["fit-head", "--features", "absent", *HEAD],
    "eval": ["eval", "--head", "absent", "--canon-mode", "none"],
}


@no_cuda
@pytest.mark.parametrize("stage", sorted(ERRORS))
def test_device_cuda_without_cuda_is_a_one_line_error(stage, tmp_path, capsys):
    root = tmp_path / "data"
    for spec in ("cuda", "cuda:1"):
        err = one_line_error([*ERRORS[stage], "--device", spec], capsys, root)
        assert f"--device {spec}: this machine has no CUDA device that torch can use; use --device cpu" in err, err
    assert not root.exists() or not any(root.rglob("manifest.json"))  # nothing was built or read


@pytest.mark.parametrize("stage", sorted(ERRORS))
def test_bad_device_and_dtype_names_are_one_line_errors(stage, tmp_path, capsys):
    root = tmp_path / "data"
    err = one_line_error([*ERRORS[stage], "--device", "tpu"], capsys, root)
    assert "--device: 'tpu' must be cpu, cuda or cuda:<index>" in err, err
    err = one_line_error([*ERRORS[stage], "--dtype", "int8"], capsys, root)
    assert "--dtype: 'int8' must be one of float32, bfloat16" in err, err


def test_cache_features_dtype_float16_points_to_token_dtype(tmp_path, capsys):
    err = one_line_error([*FEATURES, "--dtype", "float16"], capsys, tmp_path / "data")
    assert "--token-dtype" in err and "'float16' is not a backbone precision" in err


def test_options_check_device_and_dtype_and_hash_dtype_only_when_not_float32(kit):
    from savla_cli.infra.errors import UserError
    from stages import cache_features, evaluate, fit_canon, fit_head

    for opts in (cache_features.Options, fit_canon.Options, fit_head.Options):
        with pytest.raises(UserError, match="--device: 'tpu'"):
            opts(device="tpu")
        with pytest.raises(UserError, match="--dtype: 'float16'"):
            opts(dtype="float16")
    ev = dict(suite="libero_spatial", tasks=[0], rotations=[0.0])
    with pytest.raises(UserError, match="--dtype"):
        evaluate.Options(**ev, dtype="half")
    assert evaluate.Options(**ev, device="cpu").params() == evaluate.Options(**ev).params()
    assert evaluate.Options(**ev, dtype="bf16").params() == dict(evaluate.Options(**ev).params(), dtype="bfloat16")
    assert fit_canon.Options(device="cpu").params(("libero_object", 0), False) == fit_canon.Options().params(
        ("libero_object", 0), False
    )
    assert fit_canon.Options(dtype="bfloat16").params(("libero_object", 0), False)["dtype"] == "bfloat16"


def test_cli_help_texts_are_the_model_layers():
    """The CLI copies savla_cli.infra.device's help strings (importing it would import torch for --help)."""
    from savla_cli.infra import device
    from savla_cli.cli import features

    assert features.DEVICE_HELP == device.DEVICE_HELP and features.DTYPE_HELP == device.DTYPE_HELP
