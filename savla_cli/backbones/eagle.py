"""`eagle`: GR00T N1.5's vision-language backbone, from a local checkpoint, with transformers' own
classes (no remote code): SigLIP vision tower -> 0.5 pixel shuffle -> `mlp1` (LayerNorm, Linear,
GELU, Linear) -> Qwen3 language model truncated after `select_layer` (12) layers; the features
are its final hidden states (after the model's RMSNorm, as `hidden_states[-1]` of a truncated
transformers model is) over the image and text tokens.

Checkpoint folder (what `save_checkpoint` writes and `EagleBackbone(path=...)` reads):

    config.json        {"vision_config": SiglipVisionConfig dict, "text_config": Qwen3Config dict,
                        "downsample_ratio": 0.5, "select_layer": 12, "image_size": 224,
                        "max_text_tokens": 48}
    model.safetensors  vision_model.*, mlp1.{0,1,3}.*, language_model.* ; GR00T-style names
                       (`backbone.eagle_model.` prefix, `vision_model.vision_model.`,
                       `language_model.model.`, `lm_head`, layers past select_layer) are accepted
    tokenizer files    loaded with AutoTokenizer from the same folder

Sequence per frame: [third-person image tokens | wrist image tokens | instruction tokens, right-
padded]; GR00T wraps them in its chat template, which is not reproduced here. No weights of
this model install offline; it is tested with a tiny random configuration.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from savla_cli.backbones.base import (LANGUAGE, THIRD_PERSON, WRIST, Backbone, TokenLayout, quiet_transformers,
                                      to_model_input)
from savla_cli.errors import UserError

CONFIG = "config.json"
WEIGHTS = "model.safetensors"
SIGLIP_MEAN = SIGLIP_STD = (0.5, 0.5, 0.5)


def pixel_shuffle(x: torch.Tensor, scale: float = 0.5) -> torch.Tensor:
    """InternVL/Eagle's pixel shuffle: (B, h, w, C) -> (B, h*scale, w*scale, C/scale^2), merging
    each 2 x 2 block of patches into one token's channels (for scale 0.5)."""
    n, w, h, c = x.shape
    x = x.reshape(n, w, int(h * scale), int(c / scale))
    x = x.permute(0, 2, 1, 3).contiguous()
    x = x.reshape(n, int(h * scale), int(w * scale), int(c / (scale * scale)))
    return x.permute(0, 2, 1, 3).contiguous()


class EagleModel(nn.Module):
    """The three parts, with the module names of the checkpoint."""

    def __init__(self, cfg: dict):
        super().__init__()
        from transformers import Qwen3Config, Qwen3Model, SiglipVisionConfig, SiglipVisionModel

        self.cfg = cfg
        vc = SiglipVisionConfig(**cfg["vision_config"])
        tc = Qwen3Config(**dict(cfg["text_config"], num_hidden_layers=cfg["select_layer"]))
        self.vision_model = SiglipVisionModel(vc)
        r = int(round(1 / cfg["downsample_ratio"]))
        vit, llm = vc.hidden_size * r * r, tc.hidden_size
        self.mlp1 = nn.Sequential(nn.LayerNorm(vit), nn.Linear(vit, llm), nn.GELU(), nn.Linear(llm, llm))
        self.language_model = Qwen3Model(tc)

    def image_tokens(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, (S/14/2)^2, D_llm)."""
        v = self.vision_model(pixel_values=pixel_values).last_hidden_state  # (B, g*g, C)
        B, n, C = v.shape
        g = int(round(n ** 0.5))
        v = pixel_shuffle(v.reshape(B, g, g, C), self.cfg["downsample_ratio"])  # (B, g/2, g/2, 4C)
        return self.mlp1(v.reshape(B, -1, v.shape[-1]))

    def forward(self, pixel_values: torch.Tensor, input_ids: torch.Tensor, text_mask: torch.Tensor,
                n_images: int) -> torch.Tensor:
        """pixel_values (B * n_images, 3, S, S), input_ids/text_mask (B, L) -> (B, n_images*m + L, D)."""
        img = self.image_tokens(pixel_values)  # (B*n_images, m, D)
        B = input_ids.shape[0]
        img = img.reshape(B, -1, img.shape[-1])
        txt = self.language_model.get_input_embeddings()(input_ids)
        emb = torch.cat([img, txt], 1)
        mask = torch.cat([torch.ones(img.shape[:2], dtype=torch.long), text_mask.long()], 1)
        return self.language_model(inputs_embeds=emb, attention_mask=mask).last_hidden_state


def _rename(sd: dict[str, torch.Tensor], model: EagleModel) -> dict[str, torch.Tensor]:
    """Map GR00T / transformers-4 checkpoint names onto this module's; drop unused weights."""
    want = set(model.state_dict())
    n_layers = model.cfg["select_layer"]
    out = {}
    for k, v in sd.items():
        k = k.removeprefix("backbone.").removeprefix("eagle_model.")
        if k.startswith("vision_model.vision_model.") and k not in want:
            k = "vision_model." + k[len("vision_model.vision_model."):]
        if k.startswith("language_model.model."):
            k = "language_model." + k[len("language_model.model."):]
        if k.startswith("language_model.layers."):
            if int(k.split(".")[2]) >= n_layers:
                continue  # truncated after select_layer
        if k.startswith("language_model.lm_head") or k not in want:
            continue
        out[k] = v
    return out


def load_checkpoint(path) -> tuple[EagleModel, object]:
    """(EagleModel in eval mode, tokenizer) from a checkpoint folder; raises on missing weights."""
    from safetensors.torch import load_file
    from transformers import AutoTokenizer

    path = Path(path)
    if not (path / CONFIG).is_file() or not (path / WEIGHTS).is_file():
        raise UserError(f"--eagle-path: {path} needs {CONFIG} and {WEIGHTS} (see savla_cli/backbones/eagle.py)")
    quiet_transformers()
    cfg = json.loads((path / CONFIG).read_text())
    model = EagleModel(cfg)
    sd = _rename(load_file(path / WEIGHTS), model)
    missing = sorted(set(model.state_dict()) - set(sd))
    if missing:
        raise UserError(f"--eagle-path: {path / WEIGHTS} lacks {len(missing)} weights, e.g. {missing[:3]}")
    model.load_state_dict(sd, strict=True)
    tok = AutoTokenizer.from_pretrained(path, local_files_only=True)
    return model.eval(), tok


def save_checkpoint(model: EagleModel, tokenizer, path) -> None:
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / CONFIG).write_text(json.dumps(model.cfg, indent=2) + "\n")
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, path / WEIGHTS)
    tokenizer.save_pretrained(path)


class EagleBackbone(Backbone):
    name = "eagle"

    def __init__(self, path, *, image_size: int | None = None, max_text: int | None = None):
        super().__init__()
        self.model, self.tokenizer = load_checkpoint(path)
        self.frozen(self.model)
        cfg = self.model.cfg
        self.image_size = int(image_size or cfg.get("image_size", 224))
        self.max_text = int(max_text or cfg.get("max_text_tokens", 48))
        self.patch = int(cfg["vision_config"].get("patch_size", 14))
        self.dim = int(cfg["text_config"]["hidden_size"])
        g = self.image_size // self.patch
        self.grid = int(g * cfg["downsample_ratio"])
        from savla_cli.store import sha256_file

        self.params = {"weights_sha256": sha256_file(Path(path) / WEIGHTS), "image_size": self.image_size,
                       "max_text": self.max_text, "select_layer": cfg["select_layer"]}
        pad = self.tokenizer.pad_token_id
        self.pad_id = pad if pad is not None else (self.tokenizer.eos_token_id or 0)

    def layout(self, image_hw):
        H, W = image_hw
        m = self.grid * self.grid
        kinds = np.array([THIRD_PERSON] * m + [WRIST] * m + [LANGUAGE] * self.max_text, dtype=np.int8)
        # Trace the shuffle on patch coordinates: each token's centre is the mean of the patches it merges.
        g = self.image_size // self.patch
        r, c = np.meshgrid(np.arange(g), np.arange(g), indexing="ij")
        uv = np.stack([c, r], -1) * self.patch + (self.patch - 1) / 2.0  # model pixels, integer centres
        sh = pixel_shuffle(torch.from_numpy(uv[None]).double(), self.model.cfg["downsample_ratio"])
        uvm = sh.reshape(m, -1, 2).mean(1).numpy()
        centers = (uvm + 0.5) * np.array([W, H]) / self.image_size - 0.5
        size = np.array([W, H]) * (self.patch * g / self.grid) / self.image_size
        return TokenLayout(kinds=kinds, patch_centers=centers, patch_size=size, image_size=(int(H), int(W)),
                           n_frame=len(kinds))

    def _text(self, instruction: str, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = self.tokenizer(instruction, add_special_tokens=False)["input_ids"][: self.max_text]
        row = torch.full((self.max_text,), self.pad_id, dtype=torch.long)
        row[: len(ids)] = torch.tensor(ids, dtype=torch.long)
        mask = torch.arange(self.max_text) < len(ids)
        return row.expand(B, -1), mask.expand(B, -1)

    def _encode_frames(self, third_person, wrist, instruction):
        B = third_person.shape[0]
        size = (self.image_size, self.image_size)
        px = torch.stack([to_model_input(third_person, size, SIGLIP_MEAN, SIGLIP_STD),
                          to_model_input(wrist, size, SIGLIP_MEAN, SIGLIP_STD)], 1).flatten(0, 1)  # (2B, 3, S, S)
        ids, tmask = self._text(instruction, B)
        h = self.model(px, ids, tmask, n_images=2)  # (B, 2m + L, D)
        mask = torch.cat([torch.ones(B, 2 * self.grid * self.grid, dtype=torch.bool), tmask], 1)
        return (h.float() * mask[..., None]), mask

    def _encode_task(self, instruction):
        return torch.zeros(0, self.dim), torch.zeros(0, dtype=torch.bool)  # text rides in the frame tokens
