"""`tiny`: a deterministic random backbone for tests (no weights, microseconds per frame).

Each camera is average-pooled to a `grid` x `grid` patch grid and every patch colour goes
through a fixed random linear map and tanh; words of the instruction map to fixed random
vectors (a hash of the word seeds them). Same inputs, same tokens, on any machine.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

from savla_cli.backbones.base import LANGUAGE, THIRD_PERSON, WRIST, Backbone, TokenLayout


class TinyBackbone(Backbone):
    name = "tiny"

    def __init__(self, dim: int = 16, grid: int = 4, max_words: int = 8, seed: int = 0):
        super().__init__()
        self.dim, self.grid, self.max_words, self.seed = dim, grid, max_words, seed
        self.params = {"dim": dim, "grid": grid, "max_words": max_words, "seed": seed}
        g = torch.Generator().manual_seed(seed)
        self.proj = torch.randn(2, 3, dim, generator=g)  # per camera: RGB -> D0
        self.pos = torch.randn(2, grid * grid, dim, generator=g) * 0.1
        self._proj32, self._pos32 = self.proj, self.pos

    def layout(self, image_hw):
        H, W = image_hw
        n = self.grid * self.grid
        kinds = np.array([THIRD_PERSON] * n + [WRIST] * n + [LANGUAGE] * self.max_words, dtype=np.int8)

        # adaptive_avg_pool2d bins: rows [floor(i H/g), ceil((i+1) H/g)); centres from those bins
        def bins(L):
            lo = np.floor(np.arange(self.grid) * L / self.grid)
            hi = np.ceil((np.arange(self.grid) + 1) * L / self.grid)
            return (lo + hi - 1) / 2.0

        v, u = np.meshgrid(bins(H), bins(W), indexing="ij")
        centers = np.stack([u.ravel(), v.ravel()], -1)
        return TokenLayout(
            kinds=kinds,
            patch_centers=centers,
            patch_size=np.array([W / self.grid, H / self.grid]),
            image_size=(int(H), int(W)),
            n_frame=2 * n,
        )

    def _move(self):  # from the float32 draws, so a round trip through bfloat16 loses nothing
        self.proj = self._proj32.to(self.device, self.dtype)
        self.pos = self._pos32.to(self.device, self.dtype)

    def _encode_frames(self, third_person, wrist, instruction):
        out = []
        for cam, img in enumerate((third_person, wrist)):
            x = img.permute(0, 3, 1, 2).float() / 255.0
            x = torch.nn.functional.adaptive_avg_pool2d(x, self.grid)  # (B, 3, g, g)
            x = x.flatten(2).transpose(1, 2).to(self.proj.dtype)  # (B, g*g, 3), row-major patches
            out.append(torch.tanh(x @ self.proj[cam] + self.pos[cam]))
        tokens = torch.cat(out, 1)  # (B, 2 g^2, D0)
        return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)

    def _encode_task(self, instruction):
        words = instruction.lower().split()[: self.max_words]
        tokens = torch.zeros(self.max_words, self.dim)  # (L, D0)
        for i, w in enumerate(words):
            s = int.from_bytes(hashlib.sha256(f"{self.seed}|{w}".encode()).digest()[:8], "little")
            tokens[i] = torch.randn(self.dim, generator=torch.Generator().manual_seed(s))
        mask = torch.arange(self.max_words) < len(words)
        return tokens.to(self.dtype), mask  # the word table held in the backbone's dtype
