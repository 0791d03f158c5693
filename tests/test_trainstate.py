"""Training states without pickle (`savla_cli.infra.trainstate`): what fit-head and fit-canon save comes
back equal, and no file can make a loader run code. Security class 1 of the trust model
(docs/trust.md): savla before trainstate resumed with `torch.load(weights_only=False)`."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from savla_cli.infra import trainstate
from savla_cli.infra.errors import UserError

ROOT = Path(__file__).resolve().parents[1]


def test_a_training_state_comes_back_equal(tmp_path):
    """Tensors (scalar ones too), tuples, int keys (an optimizer's per-parameter state), 128-bit
    ints (a PCG64 generator's state), nan and inf: every type a resume state holds."""
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, betas=(0.95, 0.999))
    net(torch.randn(4, 3)).sum().backward()
    opt.step()
    rng = np.random.default_rng(5)
    tree = {
        "model": net.state_dict(),
        "opt": opt.state_dict(),
        "rng": rng.bit_generator.state,
        "state": {"step": 7, "losses": [[1, 0.5], [2, float("nan")]], "best": float("inf"), "none": None},
    }
    trainstate.save(tmp_path / "s.safetensors", tree)
    got = trainstate.load(tmp_path / "s.safetensors")
    assert got["opt"]["param_groups"][0]["betas"] == (0.95, 0.999)
    assert set(got["opt"]["state"]) == {0, 1} and got["opt"]["state"][0]["step"].shape == ()
    for k, v in tree["model"].items():
        assert torch.equal(got["model"][k], v)
    again = torch.optim.AdamW(torch.nn.Linear(3, 2).parameters())
    again.load_state_dict(got["opt"])  # what a resume does with it
    rng2 = np.random.default_rng(0)
    rng2.bit_generator.state = got["rng"]
    assert rng2.integers(0, 2**62) == rng.integers(0, 2**62)
    assert got["state"]["step"] == 7 and math.isnan(got["state"]["losses"][1][1]) and got["state"]["none"] is None
    assert not list(tmp_path.glob(".*"))  # the temporary name is gone


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.parametrize(
    "content, message",
    [
        ("pickle", "is a pickle"),
        ("zip", "is a pickle"),
        ("text", "is not a safetensors file"),
        ("foreign", "holds no 'savla-trainstate-1' tree"),
        ("bad-ref", "names a tensor"),
        ("deep", "is malformed"),
    ],
)
def test_a_file_that_is_not_a_training_state_is_one_line(tmp_path, content, message):
    from safetensors.torch import save_file

    path, marker = tmp_path / "resume.safetensors", tmp_path / "ran"
    if content == "pickle":
        torch.save({"x": _Payload(marker)}, path, _use_new_zipfile_serialization=False)
    elif content == "zip":
        torch.save({"x": _Payload(marker)}, path)
    elif content == "text":
        path.write_text("step 8")
    elif content == "foreign":
        save_file({"w": torch.zeros(2)}, str(path))
    else:
        tree = '{"$tensor": "t9"}' if content == "bad-ref" else "[" * 100_000 + "]" * 100_000
        save_file({"t0": torch.zeros(1)}, str(path), metadata={"format": trainstate.FORMAT, "tree": tree})
    with pytest.raises(UserError, match=message) as e:
        trainstate.load(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value) and not marker.exists()


def test_no_loader_unpickles_or_runs_shipped_code():
    """The trust model's rule, checked in every module of the product: no pickle, no
    `torch.load` (a pickle reader, weights_only or not), no `allow_pickle`, no `trust_remote_code`,
    no eval/exec."""
    found = []
    for path in sorted([*(ROOT / "savla_cli").rglob("*.py"), *(ROOT / "stages").rglob("*.py")]):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            where = f"{path.relative_to(ROOT)}:{getattr(node, 'lineno', 0)}"
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                found += [f"{where} imports {n}" for n in names if n.split(".")[0] in ("pickle", "dill", "cloudpickle")]
            elif isinstance(node, ast.Call):
                f = node.func
                name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                owner = getattr(f.value, "id", "") if isinstance(f, ast.Attribute) else ""
                if (owner, name) in (("torch", "load"), ("pickle", "load"), ("pickle", "loads")) or (
                    isinstance(f, ast.Name) and name in ("eval", "exec")
                ):
                    found.append(f"{where} calls {owner + '.' if owner else ''}{name}")
                for kw in node.keywords:
                    if kw.arg in ("allow_pickle", "trust_remote_code") and getattr(kw.value, "value", None) is True:
                        found.append(f"{where} passes {kw.arg}=True")
    assert not found, found
