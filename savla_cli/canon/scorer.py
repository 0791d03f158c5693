"""The canonicalizer of Sec. IV-C: a 0.09 M-parameter CNN scores M candidate canonical views, a
circular mean of the candidate angles gives theta_hat, a scalar gain calibrates it.

    x_k = warp(x, H(theta_k)), theta_k = 2 pi k / M            (Eq. canon-candidate)
    p = softmax_k(score(x_k));  theta_hat = atan2(sum p sin, sum p cos)   (Eq. canon-mean)
    L = (1 - cos theta_hat_0) + lam (1 - cos(theta_hat_D - sg(theta_hat_0) - D)),
        x_D = warp(x, H(D)^-1), D ~ U(-pi, pi)                  (L_canon, self-supervised)

Why a circular mean over 8 candidates 45 degrees apart can be continuous: candidate k of an image
at rotation theta shows the scene at the residual rotation theta - theta_k, so p_k = g(theta -
theta_k) / Z for one learned score profile g. For a smooth, unimodal g (e.g. exp(kappa cos phi))
sum_k g(theta - theta_k) e^{i theta_k} = M sum_{n = 1 mod M} g_n e^{i n theta}: only harmonics
n = 1, -7, 9, ... of g survive, and for a smooth g everything but n = 1 is tiny, so theta_hat
follows theta continuously. A too-peaked g (large harmonics) snaps theta_hat toward the nearest
candidate; the calibrated gain undoes the remaining shrinkage of its magnitude.
Two documented refinements, off by default (the paper's recipe): `passes` > 1 re-centres the M
candidates on the previous estimate, and `disk` scores only the rotation-invariant plane disk.
Geometry conventions: `savla_cli.canon.homography`. This module knows nothing of the simulator.

Device and precision: `Canonicalizer.set_device(device, dtype)` (or `load(..., device=, dtype=)`,
`train(..., device=, dtype=)`) puts the scorer on `device`; its weights stay float32 and a
bfloat16 dtype autocasts the scorer's convolutions only (warps, softmax, circular mean and the
loss stay float32). Inference (`theta_hat`, `estimate`) returns float64 numpy on any device. The
default, CPU float32, is the code path of before, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from savla_cli.infra import trainstate
from savla_cli.canon.homography import PlaneCamera, max_disk_radius, plane_disk_mask, warp, warp_torch
from savla_cli.infra.threads import one_thread


@dataclass
class CanonConfig:
    """The canonicalizer's settings; defaults are the paper's recipe (Sec. IV-C, V)."""

    image_size: int = 48  # candidate views are image_size^2 (equi_gr00t uses 64 px; 48 fits a 2-core CPU)
    M: int = 8  # candidates theta_k = 2 pi k / M (paper)
    widths: tuple[int, int, int] = (
        32,
        64,
        128,
    )  # 3 strided 3x3 convs, 0.09 M (docs/facts.md, "Equivariant canonicalizer")
    lam: float = 1.0  # lambda of L_canon (the paper gives no value)
    steps: int = 3000  # paper Sec. V
    lr: float = 1e-4  # paper Sec. V
    batch: int = 32  # paper Sec. V
    weight_decay: float = 0.01  # AdamW's default (the paper gives none)
    passes: int = 1  # refinement (not the paper): >1 re-centres the candidates on theta_hat and repeats
    disk: float = 0.0  # refinement (not the paper): >0 scores only the plane disk about c_ws of this
    # fraction of the largest in-view radius. The disk maps onto itself under rotation, so no candidate
    # shows the black wedges that the training warps x_D leave and real renders lack (without it the
    # scorer learns the wedges: tests/test_canon.py, bench numbers in the fit-canon report)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["widths"] = list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CanonConfig:
        d = dict(d)
        d["widths"] = tuple(d["widths"])
        return cls(**d)


class Scorer(nn.Module):
    """Three strided conv-BN-GELU layers, global average pool, a linear head: one score per view."""

    def __init__(self, widths=(32, 64, 128)):
        super().__init__()
        layers, c = [], 3
        for w in widths:
            layers += [nn.Conv2d(c, w, 3, stride=2, padding=1), nn.BatchNorm2d(w), nn.GELU()]
            c = w
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(c, 1)

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        """views (N, 3, s, s) in [0, 1] -> scores (N,)."""
        h = self.features((views - 0.5) / 0.25)  # (N, 128, s/8, s/8)
        return self.head(h.mean(dim=(2, 3))).squeeze(-1)


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def candidate_thetas(M: int) -> torch.Tensor:
    """theta_k = 2 pi k / M, (M,) float64."""
    return torch.arange(M, dtype=torch.float64) * (2 * math.pi / M)


def circular_mean(p: torch.Tensor, thetas: torch.Tensor) -> torch.Tensor:
    """theta_hat = atan2(sum_k p_k sin theta_k, sum_k p_k cos theta_k); p (..., M), thetas (..., M) or (M,)."""
    thetas = thetas.to(device=p.device, dtype=p.dtype)
    return torch.atan2((p * torch.sin(thetas)).sum(-1), (p * torch.cos(thetas)).sum(-1))


def wrap(a):
    """Angles into [-pi, pi) (numpy or torch)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def prepare(images: np.ndarray, size: int) -> np.ndarray:
    """(B, H, W, 3) uint8 upright, low-passed for sampling on a size x size grid (Gaussian, sigma =
    half the downsampling ratio, in source pixels). Candidate views are sampled from the source
    resolution so that EVERY candidate, the identity included, is a resample of the same image: a
    scorer trained with an unresampled identity candidate learns 'sharp = canonical' and snaps to it."""
    import cv2

    images = np.asarray(images)
    sigma = 0.5 * images.shape[2] / size
    if sigma <= 0.5:
        return images
    return np.stack([cv2.GaussianBlur(im, (0, 0), sigma) for im in images])


def to_tensor(images: np.ndarray) -> torch.Tensor:
    """(B, s, s, 3) uint8 -> (B, 3, s, s) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


class Canonicalizer(nn.Module):
    """Scorer + candidate geometry + gain. `theta_hat` and `canonical_view` are the inference API."""

    def __init__(self, config: CanonConfig | None = None, gain: float = 1.0):
        super().__init__()
        self.config = config or CanonConfig()
        self.scorer = Scorer(self.config.widths)
        self.gain = float(gain)
        self.dtype = torch.float32  # the scorer's compute dtype (autocast); its weights stay float32
        self._cache: dict = {}

    @property
    def device(self) -> torch.device:
        """Where the scorer's weights are (cpu unless `set_device` moved them)."""
        return next(self.scorer.parameters()).device

    def set_device(self, device=None, dtype=None) -> Canonicalizer:
        """Move the scorer to `device` ("cpu", "cuda", "cuda:N", "auto", a torch.device) and score
        in `dtype` ("float32", "bfloat16": autocast, weights stay float32); None keeps the current
        one. Returns self."""
        from savla_cli.infra.device import as_device, resolve_dtype

        if device is not None:
            self.to(as_device(device))
        if dtype is not None:
            self.dtype = resolve_dtype(dtype)
        return self

    # --- geometry at the scorer's resolution ------------------------------------------------
    def _small(self, camera: PlaneCamera) -> PlaneCamera:
        s = self.config.image_size
        return camera.resized(s, s)

    def _masks(self, cameras: list[PlaneCamera]) -> torch.Tensor | None:
        """(B, 1, s, s) CPU plane-disk masks of the `disk` refinement (one per sample's camera), or None."""
        if self.config.disk <= 0:
            return None
        out = []
        for camera in cameras:
            key = repr(camera.to_dict())
            if key not in self._cache:
                cam = self._small(camera)
                m = plane_disk_mask(cam, self.config.disk * max_disk_radius(cam))
                self._cache[key] = torch.from_numpy(m.astype(np.float32))[None]
            out.append(self._cache[key])
        return torch.stack(out)

    def homographies(self, cameras: list[PlaneCamera], theta: np.ndarray, to_grid: bool = True) -> torch.Tensor:
        """H(theta) for per-sample cameras, theta (B, ...) -> (B, ..., 3, 3). to_grid: the map from
        the scorer's s x s output grid to source pixels, H(theta) S^-1 (S: source -> grid pixels);
        else H(theta) in source pixels."""
        theta = np.asarray(theta, float)
        out = []
        for c, t in zip(cameras, theta):
            H = c.homography(t)
            if to_grid:
                H = H @ np.linalg.inv(self._small(c).K @ np.linalg.inv(c.K))
            out.append(H)
        return torch.from_numpy(np.stack(out)).float()

    # --- scoring ------------------------------------------------------------------------------
    def scores(self, x: torch.Tensor, H: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Scores (B, K) of the candidate views warp(x, H[:, k]) on the s x s grid; x (B, 3, H, W) at
        source resolution, H (B, K, 3, 3) grid -> source pixels, mask (B, 1, s, s) or None."""
        from savla_cli.infra.device import autocast

        B, K = H.shape[:2]
        s = self.config.image_size
        H = H.to(x.device)
        views = warp_torch(x.repeat_interleave(K, 0), H.reshape(B * K, 3, 3), size=(s, s))  # (B*K, 3, s, s)
        if mask is not None:
            views = views * mask.to(x.device).repeat_interleave(K, 0)
        with autocast(views.device, self.dtype):  # a no-op for float32
            out = self.scorer(views)
        return out.float().reshape(B, K)

    def raw_theta(
        self, x: torch.Tensor, cameras: list[PlaneCamera], centre: np.ndarray | None = None, passes: int | None = None
    ) -> torch.Tensor:
        """Ungained theta_hat (B,) of prepared images x (B, 3, H, W) in [0, 1] (Eq. canon-mean). `centre`
        (B,) shifts the candidates to centre + theta_k; each extra pass re-centres on the estimate.
        x is moved to the scorer's device; the result stays there (float32, with its graph)."""
        x = x.to(self.device)
        M = self.config.M
        thetas = candidate_thetas(M)
        centre = np.zeros(len(x)) if centre is None else np.asarray(centre, float)
        mask = self._masks(cameras)
        for _ in range(passes or self.config.passes):
            cand = centre[:, None] + thetas.numpy()[None]  # (B, M)
            p = F.softmax(self.scores(x, self.homographies(cameras, cand), mask), dim=-1)
            est = circular_mean(p, thetas)  # relative to centre
            theta = torch.from_numpy(centre).to(device=est.device, dtype=est.dtype) + est
            centre = wrap(theta.detach().double().cpu().numpy())
        return wrap(theta)

    # --- inference API ------------------------------------------------------------------------
    @torch.no_grad()
    def theta_hat(self, images: np.ndarray, camera) -> np.ndarray:
        """Calibrated scene-rotation estimates (B,) radians (float64) for upright uint8 images
        (B, H, W, 3) (or one (H, W, 3): a float64 scalar) seen by the canonical `camera` (its size
        must be the images'), or by cameras[i] per image (a list of B cameras). One batched pass
        on the scorer's device."""
        images = np.asarray(images)
        single = images.ndim == 3
        theta = self.estimate(images[None] if single else images, camera)
        return theta[0] if single else theta

    @torch.no_grad()
    def estimate(
        self, images: np.ndarray, camera, *, passes: int | None = None, gained: bool = True, batch: int | None = None
    ) -> np.ndarray:
        """theta_hat (B,) float64 radians of upright uint8 images (B, H, W, 3): `camera` one
        PlaneCamera for all or a list of B; passes: override config.passes; gained=False gives
        the raw estimate (what calibration fits the gain on); batch: images per forward pass (None:
        all B in one; on CPU a chunked run may differ from the one-pass one in the last bits)."""
        images = np.asarray(images)
        cameras = list(camera) if isinstance(camera, (list, tuple)) else [camera] * len(images)
        if len(cameras) != len(images):
            raise ValueError(f"{len(cameras)} cameras for {len(images)} images")
        for cam in {id(c): c for c in cameras}.values():
            if images.shape[1:3] != (cam.height, cam.width):
                raise ValueError(
                    f"images are {images.shape[2]}x{images.shape[1]} but the camera is "
                    f"{cam.width}x{cam.height}; pass camera.resized(...)"
                )
        was = self.training
        self.eval()
        try:
            step = batch or max(len(images), 1)
            out = []
            for lo in range(0, len(images), step):
                x = to_tensor(prepare(images[lo : lo + step], self.config.image_size))
                out.append(self.raw_theta(x, cameras[lo : lo + step], passes=passes).double().cpu().numpy())
            raw = np.concatenate(out) if out else np.zeros(0)
        finally:
            self.train(was)
        return wrap(self.gain * raw) if gained else raw

    @staticmethod
    def canonical_view(image: np.ndarray, theta_hat: float, camera: PlaneCamera) -> np.ndarray:
        """warp(x, H(theta_hat)): the canonical view of one upright uint8 image at full resolution."""
        return warp(image, camera.homography(float(theta_hat)))

    # --- training -----------------------------------------------------------------------------
    def loss(
        self, x: torch.Tensor, cameras: list[PlaneCamera], delta: np.ndarray, x_delta: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, dict]:
        """L_canon on prepared canonical frames x (B, 3, H, W) with offsets delta (B,) radians.
        x_delta: the frames at scene rotation delta (e.g. re-rendered by the simulator); default the
        paper's synthetic view warp(x, H(delta)^-1).

        Returns the loss and the per-batch mean abs errors of theta_hat_0 and of the offset (deg)."""
        if x_delta is None:
            HDinv = self.homographies(cameras, -np.asarray(delta), to_grid=False)  # H(D)^-1 = H(-D)
            x_delta = warp_torch(x, HDinv.to(x.device))  # (B, 3, H, W): the frame at scene rotation D
        th0 = self.raw_theta(x, cameras, passes=1)
        thD = self.raw_theta(x_delta, cameras, passes=1)
        d = torch.as_tensor(delta, dtype=thD.dtype, device=thD.device)
        l0 = 1 - torch.cos(th0)
        l1 = 1 - torch.cos(thD - th0.detach() - d)
        loss = (l0 + self.config.lam * l1).mean()
        with torch.no_grad():
            stats = {
                "err0_deg": float(torch.rad2deg(wrap(th0).abs()).mean()),
                "errD_deg": float(torch.rad2deg(wrap(thD - d).abs()).mean()),
            }
        return loss, stats


def fit_gain(raw: np.ndarray, true: np.ndarray) -> float:
    """The scalar g minimising sum (g raw - true)^2 (least squares through 0, angles in radians)."""
    raw, true = np.asarray(raw, float), np.asarray(true, float)
    den = float(raw @ raw)
    return float(raw @ true / den) if den > 1e-12 else 1.0


def init_weights(model: Canonicalizer, seed: int) -> None:
    """Draw the scorer's initial weights (and fresh BatchNorm statistics) from `seed` alone, without
    touching the global torch generator: torch seeds that one at random in every process, so weights
    drawn from it at construction differ from run to run."""
    gen = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        for m in model.scorer.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):  # torch's own default init, from `gen`
                nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=gen)
                if m.bias is not None:
                    bound = 1 / math.sqrt(nn.init._calculate_fan_in_and_fan_out(m.weight)[0])
                    nn.init.uniform_(m.bias, -bound, bound, generator=gen)
            elif isinstance(m, nn.BatchNorm2d):
                m.reset_parameters()  # ones, zeros and fresh running statistics: no randomness


def train(
    model: Canonicalizer,
    frames: np.ndarray,
    cameras: list[PlaneCamera],
    camera_index: np.ndarray,
    *,
    seed: int = 0,
    on_step=None,
    pairs: dict | None = None,
    pair_frac: float = 0.5,
    reinit: bool = True,
    device=None,
    dtype=None,
    resume_path=None,
    save_every: int = 250,
) -> list[float]:
    """Self-supervised training on canonical frames (N, H, W, 3) uint8, already `prepare`d.

    camera_index (N,) picks each frame's camera. on_step(step, loss, stats) is called every step.
    pairs (not the paper): {"x0", "xd" (P, H, W, 3) prepared, "delta" (P,) radians, "camera" (P,)},
    a canonical frame and the simulator's render of it at scene rotation delta; round(pair_frac *
    batch) samples of every batch are such pairs, the rest the paper's synthetic warps (whose
    Delta covers the full circle). reinit (default): the scorer starts from weights drawn from
    `seed` (`init_weights`), so the trained weights are a pure function of seed, data and config;
    False continues from the model's current weights. device / dtype (`Canonicalizer.set_device`;
    None: the model's own, cpu and float32 unless moved): where the steps run and the scorer's
    autocast dtype (bfloat16 mixed precision keeps float32 weights, optimizer state and loss); the
    initial weights are drawn on the CPU, so every device starts from the same ones.
    resume_path (a file, or None): every save_every steps the whole training state (weights,
    BatchNorm statistics, optimizer, the batch generator's state, the losses so far) is written
    there (a temporary name, then a rename); when the file exists, training continues from it, and
    the resumed run's weights and losses are the uninterrupted run's. Returns the loss per step."""
    cfg = model.config
    from savla_cli.infra.device import as_device

    dev = model.device if device is None else as_device(device)
    if reinit:
        model.to("cpu")  # the initial weights come from a CPU generator, the same on every device
        init_weights(model, seed)
    model.set_device(dev, dtype)
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    model.train()
    losses, start = [], 0
    if resume_path is not None and Path(resume_path).exists():
        saved = trainstate.load(resume_path)
        model.scorer.load_state_dict(saved["scorer"])
        opt.load_state_dict(saved["opt"])
        rng.bit_generator.state = saved["rng"]
        losses, start = list(saved["losses"]), int(saved["step"])

    def save_resume(step: int) -> None:
        state = {"scorer": model.scorer.state_dict(), "opt": opt.state_dict(), "rng": rng.bit_generator.state}
        trainstate.save(Path(resume_path), {**state, "losses": losses, "step": step})

    n_pair = int(round(pair_frac * cfg.batch)) if pairs is not None else 0
    for step in range(start, cfg.steps):
        idx = rng.integers(0, len(frames), cfg.batch - n_pair)
        x = to_tensor(frames[idx]).to(dev)
        delta = rng.uniform(-math.pi, math.pi, cfg.batch - n_pair)
        cams = [cameras[i] for i in camera_index[idx]]
        if n_pair:
            j = rng.integers(0, len(pairs["x0"]), n_pair)
            pc = [cameras[i] for i in pairs["camera"][j]]
            parts = [to_tensor(pairs["xd"][j]).to(dev)]
            if len(idx):
                parts.insert(0, warp_torch(x, model.homographies(cams, -delta, to_grid=False).to(dev)))
            x_delta = torch.cat(parts)
            x = torch.cat([x, to_tensor(pairs["x0"][j]).to(dev)])
            delta, cams = np.concatenate([delta, pairs["delta"][j]]), cams + pc
            loss, stats = model.loss(x, cams, delta, x_delta=x_delta)
        else:
            loss, stats = model.loss(x, cams, delta)
        opt.zero_grad(set_to_none=True)
        with one_thread(dev.type):  # oneDNN's conv weight gradients sum in a thread-count-dependent order
            loss.backward()
        opt.step()
        losses.append(loss.item())
        if on_step is not None:
            on_step(step, losses[-1], stats)
        if resume_path is not None and (step + 1) % save_every == 0 and step + 1 < cfg.steps:
            save_resume(step + 1)
    model.eval()
    return losses


def save(model: Canonicalizer, folder, cameras: dict[str, PlaneCamera], gains: dict[str, float] | None = None) -> None:
    """weights.safetensors + canon.json: config, gain (for config.passes), gains per pass count,
    and the canonical camera of each task by key ("suite/task_index")."""
    import json

    from safetensors.torch import save_file

    folder = Path(folder)
    save_file(
        {k: v.detach().cpu().contiguous() for k, v in model.scorer.state_dict().items()}, folder / "weights.safetensors"
    )
    (folder / "canon.json").write_text(
        json.dumps(
            {
                "config": model.config.to_dict(),
                "gain": model.gain,
                "gains": gains or {str(model.config.passes): model.gain},
                "cameras": {k: c.to_dict() for k, c in cameras.items()},
            },
            indent=2,
        )
        + "\n"
    )


def load(folder, passes: int | None = None, *, device=None, dtype=None) -> tuple[Canonicalizer, dict[str, PlaneCamera]]:
    """The trained Canonicalizer (eval mode) and its cameras by "suite/task_index", from a fit-canon
    artifact folder. passes: override the artifact's pass count (1 = the paper's recipe) and its gain.
    device / dtype: `Canonicalizer.set_device` (None: cpu, float32)."""
    import json

    from safetensors.torch import load_file

    folder = Path(folder)
    meta = json.loads((folder / "canon.json").read_text())
    config = CanonConfig.from_dict(meta["config"])
    gain = meta["gain"]
    if passes is not None:
        if str(passes) not in meta.get("gains", {}):
            raise ValueError(
                f"no gain calibrated for passes={passes} in {folder} (have {sorted(meta.get('gains', {}))})"
            )
        config.passes, gain = int(passes), meta["gains"][str(passes)]
    model = Canonicalizer(config, gain=gain)
    model.scorer.load_state_dict(load_file(folder / "weights.safetensors"))
    model.set_device(device, dtype)
    model.eval()
    return model, {k: PlaneCamera.from_dict(c) for k, c in meta["cameras"].items()}


__all__ = [
    "CanonConfig",
    "Scorer",
    "Canonicalizer",
    "candidate_thetas",
    "circular_mean",
    "count_params",
    "fit_gain",
    "init_weights",
    "train",
    "save",
    "load",
    "wrap",
    "prepare",
    "to_tensor",
]
