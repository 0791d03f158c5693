"""The closed-loop policy of the paper: canonicalizer -> canonical view -> frozen backbone -> head.

At each query the policy gets the observation of the (virtually rotated) scene and returns an
action chunk in that same rotated frame:

    theta_hat  = canonicalizer(x)                (or 0, or the true angle: `canon_mode`)
    x_c        = warp(x, H(theta_hat))           the canonical view for the frozen backbone
    C0         = backbone(x_c, wrist, instruction)
    SAVLA:     C1 = xi(theta_hat) = Rz(theta_hat) xi0;  state in the rotated frame;
               the equivariant head returns actions in the rotated frame directly.
    baseline:  state -> canonical frame by Rz(-theta_hat); actions back by Rz(theta_hat)
               (the paper's "GR00T N1.5 + canonicalization (full)"); with canon_mode none the
               baseline sees the raw image and state, as plain GR00T does.

canon_mode: learned (the fitted canonicalizer), none (theta_hat = 0, no warp: "w/o
canonicalization"), oracle-angle (the true angle, image still warped), oracle-view (the true
angle and the true canonical render; the simulator must render the unrotated camera).
The theta_hat + warp step is `savla_cli.policy.frontend`, shared with cache-features' consistent recipe.
This module assembles parts; it knows nothing of the store layout or of the simulator.

Device and precision (`Policy(..., device=, dtype=)`): the head, the backbone and the
canonicalizer run on `device`; actions come back as float64 numpy whatever it is. The head keeps
float32 weights and runs in float32 unless dtype is bfloat16, which autocasts its forward passes
(and puts the backbone's weights and the canonicalizer's scorer in bfloat16). bfloat16 breaks the
SAVLA head's equivariance bound: rotated inputs give rotated actions within 1e-4 in float32 (5e-7
measured for a small untrained head, outputs ~3), but only within ~2e-2 under bfloat16 autocast
(1.5e-2 to 1.8e-2 measured on the CPU), which is why float32 is the default. The noise of
the flow sampler is drawn on the CPU from the caller's generator on every device, so a seed gives
the same noise on a GPU as on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from savla_cli.policy import frontend
from savla_cli.backbones.base import THIRD_PERSON, Backbone
from savla_cli.canon.homography import PlaneCamera, reference_points, rotate_reference_points
from savla_cli.infra.device import autocast
from savla_cli.policy import treatments as TR
from savla_cli.policy.frontend import CANON_MODES, WARPING_MODES
from savla_cli.policy.treatments import TREATMENTS
from savla_cli.geometry.rotations import rz
from savla_cli.geometry.state_action import rotate_raw_action, rotate_raw_state, typed_state, untyped_action
from savla_cli.policy.normalize import Normalizer
from savla_cli.infra.timing import untimed


def condition_vectors(n_tokens: int, tp_index: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """C1 (..., N_c, 3): xi at the third-person token positions, zero elsewhere (Eq. vector-condition)."""
    out = np.zeros(xi.shape[:-2] + (n_tokens, 3), dtype=np.float64)
    out[..., tp_index, :] = xi
    return out


def _module_device(module: torch.nn.Module) -> torch.device:
    """Where a module's first parameter is (cpu for one without parameters)."""
    p = next(iter(module.parameters()), None)
    return p.device if p is not None else torch.device("cpu")


@dataclass
class TaskBinding:
    """What the policy precomputes per task: instruction, canonical camera, xi0, token positions."""

    instruction: str
    camera: PlaneCamera
    c_ws: np.ndarray
    xi0: np.ndarray  # (N_3p, 3) reference points relative to c_ws
    tp_index: np.ndarray  # positions of the third-person tokens in C0
    patch_centers: np.ndarray  # (N_3p, 2) the tokens' patch centres in pixels of the input image
    patch_size: np.ndarray  # (2,) their patch extent (width, height), pixels


class Policy:
    """A head with its backbone, canonicalizer and normalizer, acting in the rotated frame."""

    def __init__(
        self,
        head: torch.nn.Module,
        head_kind: str,
        backbone: Backbone,
        normalizer: Normalizer,
        *,
        canonicalizer=None,
        canon_mode: str = "learned",
        steps: int | None = None,
        device=None,
        dtype=None,
        treatment: str = "none",
    ):
        """device: "cpu", "cuda", "cuda:N", "auto" or a torch.device (None: cpu, or where the
        parts already are: nothing is moved); dtype: "float32" (None: the default) or "bfloat16"
        (module docstring: it breaks the float32 equivariance bound). The head, backbone and
        canonicalizer are moved in place."""
        from savla_cli.infra.device import as_device, resolve_dtype

        if canon_mode not in CANON_MODES:
            raise ValueError(f"canon_mode must be one of {CANON_MODES}")
        if canon_mode == "learned" and canonicalizer is None:
            raise ValueError("canon_mode 'learned' needs a canonicalizer")
        if treatment not in TREATMENTS:
            raise ValueError(f"treatment must be one of {TREATMENTS}")
        if treatment != "none" and canon_mode not in WARPING_MODES:
            raise ValueError(f"treatment {treatment} treats the warp's wedge: it needs a canon_mode in {WARPING_MODES}")
        self.device = as_device(device) if device is not None else _module_device(head)
        self.dtype = resolve_dtype(dtype)
        if device is not None or dtype is not None:
            head.to(self.device)  # weights stay float32: bfloat16 autocasts the forward passes
            backbone.to(self.device, self.dtype)
            if canonicalizer is not None and hasattr(canonicalizer, "set_device"):
                canonicalizer.set_device(self.device, self.dtype)
        self.head = head.eval()
        self.kind = head_kind
        self.backbone = backbone
        self.norm = normalizer
        self.canon = canonicalizer
        self.canon_mode = canon_mode
        self.steps = steps
        self.treatment = treatment
        self.task: TaskBinding | None = None

    def bind_task(self, instruction: str, camera: PlaneCamera, c_ws: np.ndarray) -> TaskBinding:
        """Precompute per-task constants; `camera` is the canonical (unrotated) third-person camera."""
        layout = self.backbone.layout((camera.height, camera.width))
        xi0 = reference_points(camera, layout.patch_centers)
        self.task = TaskBinding(
            instruction, camera, np.asarray(c_ws, float), xi0, layout.indices(THIRD_PERSON),
            layout.patch_centers, layout.patch_size,
        )  # fmt: skip
        return self.task

    def estimate_theta(self, image: np.ndarray, theta_true: float) -> float:
        return frontend.estimate_theta(self.canon_mode, self.canon, image, self.task.camera, theta_true)

    def canonical_image(self, image: np.ndarray, theta_hat: float) -> np.ndarray:
        return frontend.canonical_image(self.canon_mode, image, theta_hat, self.task.camera)

    @torch.no_grad()
    def act(
        self,
        third_person: np.ndarray,
        wrist: np.ndarray,
        state8: np.ndarray,
        theta_true: float = 0.0,
        generator: torch.Generator | None = None,
        timer=None,
        true_view: np.ndarray | None = None,
    ) -> tuple[np.ndarray, dict]:
        """One query: upright uint8 images, the raw 8-D state in the rotated frame -> an action
        chunk (T_p, 7) in the rotated frame and {theta_hat}. timer: a `savla_cli.infra.timing.PhaseTimer`
        to be told the phases "canonicalizer" (theta_hat and the warp), "backbone" and "head"
        (frames, normalization and the head's sampling). true_view: the true canonical render of
        the same scene, for the oracle treatments (`savla_cli.policy.treatments`)."""
        phase = timer or untimed
        t = self.task
        keep = None
        with phase("canonicalizer"):
            view, theta_hat = frontend.front_end(
                third_person, t.camera, mode=self.canon_mode, canonicalizer=self.canon, theta_true=theta_true
            )
            if self.treatment != "none":
                valid = TR.coverage(t.camera, theta_hat)
                view = TR.treat_view(
                    self.treatment, view, valid, image=third_person, camera=t.camera, theta_hat=theta_hat,
                    true_view=true_view,
                )  # fmt: skip
                keep = TR.token_keep(self.treatment, TR.token_coverage(valid, t.patch_centers, t.patch_size))
        with phase("backbone"):
            cond = self.backbone.encode(view, wrist, t.instruction)
            c_sca = cond.tokens().float()  # (1, N_c, D0)
            c_mask = cond.mask()
            if keep is not None:  # mask-wedge: the head does not attend to tokens mostly in the wedge
                c_mask = c_mask.clone()
                c_mask[0, torch.from_numpy(t.tp_index)] &= torch.from_numpy(keep)
        with phase("head"):
            dev = self.device
            if self.kind == "savla":
                xi = rotate_reference_points(t.xi0, theta_hat)  # (N_3p, 3): Eq. anchors
                state = state8
            else:
                xi = t.xi0  # the baseline ignores C1; it gets its frame from the state transform
                state = state8 if self.canon_mode == "none" else rotate_raw_state(state8, rz(-theta_hat), t.c_ws)
            c_vec = torch.from_numpy(condition_vectors(c_sca.shape[1], t.tp_index, xi)).float()[None]
            s_vec, s_sca = typed_state(state, t.c_ws)
            s_vec = self.norm.apply("s_vec", torch.from_numpy(s_vec).float()[None])
            s_sca = self.norm.apply("s_sca", torch.from_numpy(s_sca).float()[None])
            noise = None
            if dev.type != "cpu":  # the CPU draw sample() would make, so a seed means one noise everywhere
                T = self.head.cfg.horizon
                noise = (
                    torch.randn(1, T, 2, 3, generator=generator).to(dev),
                    torch.randn(1, T, 1, generator=generator).to(dev),
                )
                s_vec, s_sca, c_sca, c_vec, c_mask = (v.to(dev) for v in (s_vec, s_sca, c_sca, c_vec, c_mask))
            with autocast(dev, self.dtype):  # a no-op for float32
                a_vec, a_sca = self.head.sample(
                    s_vec, s_sca, c_sca, c_vec, c_mask, noise=noise, steps=self.steps, generator=generator
                )
            a_vec, a_sca = a_vec.float().cpu(), a_sca.float().cpu()  # themselves on CPU float32
            a_vec = self.norm.invert("a_vec", a_vec)[0].double().numpy()  # (T_p, 2, 3)
            a_sca = self.norm.invert("a_sca", a_sca)[0].double().numpy()  # (T_p, 1)
            chunk = untyped_action(a_vec, a_sca)  # (T_p, 7)
            if self.kind != "savla" and self.canon_mode != "none":
                chunk = rotate_raw_action(chunk, rz(theta_hat))
        return chunk, {"theta_hat": theta_hat}
