"""`eagle`: GR00T N1.5's vision-language backbone, from a local checkpoint, with transformers' own
classes (no remote code): SigLIP vision tower -> (optional 0.5 pixel shuffle) -> `mlp1` projector ->
Qwen3 language model truncated after `select_layer` (12) layers; the features are its final hidden
states (after the model's RMSNorm, as `hidden_states[-1]` of a truncated transformers model is)
over the image and text tokens.

Two checkpoint folders are read (`--eagle-path`):

savla's own (what `save_checkpoint` writes):
    config.json        {"vision_config": SiglipVisionConfig dict, "text_config": Qwen3Config dict,
                        "downsample_ratio": 0.5, "select_layer": 12, "image_size": 224,
                        "max_text_tokens": 48, optional "use_pixel_shuffle" (default true) and
                        "mlp_connector_layers" (default 2: LayerNorm, Linear, GELU, Linear)}
    model.safetensors  vision_model.*, mlp1.*, language_model.*
    tokenizer files    loaded with AutoTokenizer from the same folder

GR00T N1.5 as published (docs/facts.md, "GR00T N1.5 checkpoint layout"):
    config.json        GR00T's own: "backbone_cfg" holds select_layer (12) and project_to_dim
                       (null), but not the Eagle architecture
    model-0000i-of-0000N.safetensors + model.safetensors.index.json ("weight_map": name -> shard)
                       backbone weights under `backbone.eagle_model.` (`vision_model.vision_model.`,
                       `mlp1.`, `language_model.model.`, `language_model.lm_head`), the action head
                       under `action_head.` (ignored: savla trains its own head; the count is logged)
    The Eagle 2.5 VL architecture (its config.json) and tokenizer ship with GR00T's code, in
    gr00t/model/backbone/eagle2_hg_model/: `--eagle-config` names that folder (default: the one of
    an installed `gr00t` package). N1.5's vision tokens skip the pixel shuffle and its `mlp1` is
    one Linear: 256 tokens per 224 px image.

Sequence per frame: [third-person image tokens | wrist image tokens | instruction tokens, right-
padded]; GR00T wraps them in its chat template, which is not reproduced here. No weights of
this model install offline; it is tested with tiny random checkpoints in both layouts.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from savla_cli.backbones.base import (
    LANGUAGE,
    THIRD_PERSON,
    WRIST,
    Backbone,
    TokenLayout,
    quiet_transformers,
    to_model_input,
)
from savla_cli.infra.errors import UserError

CONFIG = "config.json"
WEIGHTS = "model.safetensors"
INDEX = "model.safetensors.index.json"  # a sharded checkpoint's weight_map
GROOT_BACKBONE = "backbone.eagle_model."  # GR00T N1.5's prefix of the Eagle weights
GROOT_ACTION_HEAD = "action_head."
EAGLE_CONFIG_DIR = "gr00t/model/backbone/eagle2_hg_model"  # in an Isaac-GR00T checkout
SIGLIP_MEAN = SIGLIP_STD = (0.5, 0.5, 0.5)
MAX_TEXT_TOKENS = 48


def pixel_shuffle(x: torch.Tensor, scale: float = 0.5) -> torch.Tensor:
    """InternVL/Eagle's pixel shuffle: (B, h, w, C) -> (B, h*scale, w*scale, C/scale^2), merging
    each 2 x 2 block of patches into one token's channels (for scale 0.5; scale 1 is the identity)."""
    n, w, h, c = x.shape
    x = x.reshape(n, w, int(h * scale), int(c / scale))
    x = x.permute(0, 2, 1, 3).contiguous()
    x = x.reshape(n, int(h * scale), int(w * scale), int(c / (scale * scale)))
    return x.permute(0, 2, 1, 3).contiguous()


def token_ratio(cfg: dict) -> float:
    """Tokens per patch side: the downsample ratio with the pixel shuffle, 1 without it."""
    return float(cfg["downsample_ratio"]) if cfg.get("use_pixel_shuffle", True) else 1.0


class EagleModel(nn.Module):
    """The three parts, with the module names of the checkpoint."""

    def __init__(self, cfg: dict):
        super().__init__()
        from transformers import Qwen3Config, Qwen3Model, SiglipVisionConfig, SiglipVisionModel

        self.cfg = cfg
        # The attention-pooling head is never used (the tokens are last_hidden_state), so it is not built.
        vc = SiglipVisionConfig(**dict(cfg["vision_config"], vision_use_head=False))
        tc = Qwen3Config(**dict(cfg["text_config"], num_hidden_layers=cfg["select_layer"]))
        self.vision_model = SiglipVisionModel(vc)
        r = int(round(1 / token_ratio(cfg)))
        vit, llm = vc.hidden_size * r * r, tc.hidden_size
        layers = int(cfg.get("mlp_connector_layers", 2))
        if layers == 2 and r > 1:
            self.mlp1 = nn.Sequential(nn.LayerNorm(vit), nn.Linear(vit, llm), nn.GELU(), nn.Linear(llm, llm))
        elif layers == 1:
            self.mlp1 = nn.Sequential(nn.Linear(vit, llm))
        else:
            raise UserError(
                f"--eagle-path: mlp_connector_layers {layers} with use_pixel_shuffle "
                f"{cfg.get('use_pixel_shuffle', True)} is no projector Eagle builds (1, or 2 with the shuffle)"
            )
        self.language_model = Qwen3Model(tc)

    def image_tokens(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, m, D_llm), m = (S/14 * token_ratio)^2."""
        v = self.vision_model(pixel_values=pixel_values).last_hidden_state  # (B, g*g, C)
        B, n, C = v.shape
        g = int(round(n**0.5))
        v = pixel_shuffle(v.reshape(B, g, g, C), token_ratio(self.cfg))  # (B, g*r, g*r, C/r^2)
        return self.mlp1(v.reshape(B, -1, v.shape[-1]))

    def forward(
        self, pixel_values: torch.Tensor, input_ids: torch.Tensor, text_mask: torch.Tensor, n_images: int
    ) -> torch.Tensor:
        """pixel_values (B * n_images, 3, S, S), input_ids/text_mask (B, L) -> (B, n_images*m + L, D)."""
        img = self.image_tokens(pixel_values)  # (B*n_images, m, D)
        B = input_ids.shape[0]
        img = img.reshape(B, -1, img.shape[-1])
        txt = self.language_model.get_input_embeddings()(input_ids)
        emb = torch.cat([img, txt], 1)
        mask = torch.cat([torch.ones(img.shape[:2], dtype=torch.long, device=img.device), text_mask.long()], 1)
        return self.language_model(inputs_embeds=emb, attention_mask=mask).last_hidden_state


# ------------------------------------------------------------------ reading a checkpoint folder


def _read_json(path: Path, what: str) -> dict:
    try:
        v = json.loads(path.read_text())
    except OSError as e:
        raise UserError(f"--eagle-path: cannot read {path} ({e.strerror or e})") from None
    except ValueError as e:
        raise UserError(f"--eagle-path: {path} is not JSON ({e}); it should be {what}") from None
    if not isinstance(v, dict):
        raise UserError(f"--eagle-path: {path} is not a JSON object; it should be {what}")
    return v


def installed_eagle_config() -> Path | None:
    """gr00t/model/backbone/eagle2_hg_model of an installed `gr00t` package (found, not imported)."""
    try:
        spec = importlib.util.find_spec("gr00t")
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(list(spec.submodule_search_locations)[0]) / "model" / "backbone" / "eagle2_hg_model"
    return folder if (folder / CONFIG).is_file() else None


def _from_eagle_config(ecfg: dict, select_layer: int, where: Path) -> dict:
    """savla's config from an Eagle 2.5 VL config.json (GR00T N1.5's backbone) and GR00T's select_layer."""

    def bad(what: str) -> UserError:
        return UserError(f"--eagle-config: {where} {what}; give {EAGLE_CONFIG_DIR} of an Isaac-GR00T checkout")

    vc, tc = ecfg.get("vision_config"), ecfg.get("text_config")
    if not isinstance(vc, dict) or not isinstance(tc, dict):
        raise bad("has no vision_config and text_config (not an Eagle model config)")
    if vc.get("model_type", "siglip_vision_model") != "siglip_vision_model":
        raise bad(f"has a '{vc.get('model_type')}' vision tower; savla builds GR00T N1.5's SigLIP only")
    arch = (tc.get("architectures") or ["Qwen3ForCausalLM"])[0]
    if arch != "Qwen3ForCausalLM" and tc.get("model_type") != "qwen3":
        raise bad(f"has a {arch} language model; savla builds GR00T N1.5's Qwen3 only")
    if ecfg.get("select_layer", -1) != -1:
        raise bad(f"reads vision layer {ecfg['select_layer']}; savla reads the last one (-1), as GR00T N1.5 does")

    def plain(d: dict) -> dict:  # transformers' bookkeeping keys are no architecture
        return {k: v for k, v in d.items() if not k.startswith("_") and k not in ("architectures", "auto_map")}

    return {
        "vision_config": plain(vc),
        "text_config": plain(tc),
        "downsample_ratio": float(ecfg.get("downsample_ratio", 0.5)),
        "use_pixel_shuffle": bool(ecfg.get("use_pixel_shuffle", True)),
        "mlp_connector_layers": int(ecfg.get("mlp_connector_layers", 2)),
        "select_layer": int(select_layer),
        "image_size": int(ecfg.get("force_image_size") or vc.get("image_size", 224)),
        "max_text_tokens": MAX_TEXT_TOKENS,
    }


def resolve_config(path, eagle_config=None) -> tuple[dict, Path, str]:
    """(savla's model config, folder of the tokenizer, layout "savla" or "groot-n1.5") of a
    checkpoint folder; one-line UserErrors naming the flag and file."""
    path = Path(path)
    if not path.is_dir():
        raise UserError(f"--eagle-path: {path} is not a folder (give the checkpoint folder holding {CONFIG})")
    if not (path / CONFIG).is_file():
        raise UserError(f"--eagle-path: {path} has no {CONFIG} (give a GR00T N1.5 or savla Eagle checkpoint folder)")
    cfg = _read_json(path / CONFIG, "the checkpoint's config")
    if "backbone_cfg" not in cfg:
        if eagle_config is not None:
            raise UserError(
                f"--eagle-config: {path} is savla's own checkpoint layout, whose {CONFIG} holds the "
                f"architecture; drop --eagle-config"
            )
        if not isinstance(cfg.get("vision_config"), dict) or not isinstance(cfg.get("text_config"), dict):
            raise UserError(
                f"--eagle-path: {path / CONFIG} has neither GR00T's backbone_cfg nor vision_config and "
                f"text_config (see savla_cli/backbones/eagle.py)"
            )
        return cfg, path, "savla"
    bcfg = cfg["backbone_cfg"]
    if not isinstance(bcfg, dict):
        raise UserError(f"--eagle-path: {path / CONFIG}: backbone_cfg is not a JSON object")
    if bcfg.get("project_to_dim") is not None:
        raise UserError(
            f"--eagle-path: {path / CONFIG}: backbone_cfg.project_to_dim is {bcfg['project_to_dim']}; "
            f"savla reads GR00T N1.5 backbones without that projection (null, as released)"
        )
    folder = Path(eagle_config) if eagle_config is not None else installed_eagle_config()
    if folder is None:
        raise UserError(
            f"--eagle-path: {path} is a GR00T N1.5 checkpoint, whose Eagle architecture and tokenizer "
            f"ship with GR00T's code: pass --eagle-config FOLDER ({EAGLE_CONFIG_DIR} of an "
            f"Isaac-GR00T checkout)"
        )
    if not (folder / CONFIG).is_file():
        raise UserError(f"--eagle-config: {folder} has no {CONFIG}; give {EAGLE_CONFIG_DIR} of an Isaac-GR00T checkout")
    ecfg = _read_json(folder / CONFIG, "the Eagle 2.5 VL model config")
    return _from_eagle_config(ecfg, int(bcfg.get("select_layer", 12)), folder / CONFIG), folder, "groot-n1.5"


def weight_files(path) -> list[Path]:
    """The safetensors files of a checkpoint folder: the shards its index names, or model.safetensors."""
    path = Path(path)
    if (path / INDEX).is_file():
        index = _read_json(path / INDEX, "a safetensors index with a weight_map")
        wm = index.get("weight_map")
        if not isinstance(wm, dict) or not wm or not all(isinstance(v, str) for v in wm.values()):
            raise UserError(f"--eagle-path: {path / INDEX} has no weight_map (tensor name -> shard file)")
        shards = sorted(set(wm.values()))
        for s in shards:
            if Path(s).name != s:
                raise UserError(f"--eagle-path: {path / INDEX} names shard '{s}' outside the folder")
            if not (path / s).is_file():
                raise UserError(
                    f"--eagle-path: {path / INDEX} names shard {s}, which is missing from {path}; download every shard"
                )
        return [path / s for s in shards]
    if (path / WEIGHTS).is_file():
        return [path / WEIGHTS]
    raise UserError(f"--eagle-path: {path} has neither {WEIGHTS} nor {INDEX} with its shards")


def _own_name(k: str, want: set, n_layers: int) -> str | None:
    """This module's name for a checkpoint tensor (GR00T / transformers-4 names accepted), or None
    for a tensor it does not use (layers past select_layer, lm_head, GR00T's action head)."""
    k = k.removeprefix("backbone.").removeprefix("eagle_model.")
    if k.startswith("vision_model.vision_model.") and k not in want:
        k = "vision_model." + k[len("vision_model.vision_model.") :]
    if k.startswith("language_model.model."):
        k = "language_model." + k[len("language_model.model.") :]
    if k.startswith("language_model.layers.") and int(k.split(".")[2]) >= n_layers:
        return None  # truncated after select_layer
    return k if k in want else None


def _load_weights(files: list[Path], model: EagleModel) -> tuple[dict[str, torch.Tensor], int]:
    """(this module's state dict read from `files`, number of GR00T action-head tensors skipped);
    only the tensors the module uses are read."""
    from safetensors import SafetensorError, safe_open

    want, n_layers = set(model.state_dict()), int(model.cfg["select_layer"])
    sd, action_head = {}, 0
    for f in files:
        try:
            with safe_open(str(f), framework="pt") as st:
                for k in st.keys():
                    if k.startswith(GROOT_ACTION_HEAD):
                        action_head += 1
                    elif (own := _own_name(k, want, n_layers)) is not None:
                        sd[own] = st.get_tensor(k)
        except (SafetensorError, OSError) as e:
            raise UserError(f"--eagle-path: {f} is not a readable safetensors file ({e})") from None
    return sd, action_head


def load_checkpoint(path, eagle_config=None) -> tuple[EagleModel, object]:
    """(EagleModel in eval mode, tokenizer) from a checkpoint folder in either layout (module
    docstring); one-line UserErrors on missing files or weights."""
    from transformers import AutoTokenizer

    from savla_cli.infra import ui

    cfg, tok_dir, layout = resolve_config(path, eagle_config)
    files = weight_files(path)
    quiet_transformers()
    model = EagleModel(cfg)
    sd, action_head = _load_weights(files, model)
    missing = sorted(set(model.state_dict()) - set(sd))
    if missing:
        where = files[0] if len(files) == 1 else Path(path) / INDEX
        raise UserError(f"--eagle-path: {where} lacks {len(missing)} backbone weights, e.g. {missing[:3]}")
    ref = model.state_dict()
    model.load_state_dict({k: v.to(ref[k].dtype) for k, v in sd.items()}, strict=True)  # GR00T stores bf16
    if action_head:
        ui.log(f"eagle: {layout} checkpoint, ignored {action_head} action-head tensors (savla trains its own head)")
    try:
        tok = AutoTokenizer.from_pretrained(tok_dir, local_files_only=True)
    except (OSError, ValueError) as e:
        flag = "--eagle-config" if layout == "groot-n1.5" else "--eagle-path"
        raise UserError(f"{flag}: no tokenizer could be loaded from {tok_dir} ({str(e).splitlines()[0]})") from None
    return model.eval(), tok


def native_image_size(path, eagle_config=None) -> int | None:
    """The one input size a checkpoint's vision tower takes, or None where the folder cannot be read
    (its loader then reports why)."""
    try:
        return int(resolve_config(path, eagle_config)[0].get("image_size", 224))
    except (UserError, TypeError, ValueError):
        return None


def checkpoint_sha256(path) -> str:
    """sha256 of a checkpoint's weights: of model.safetensors, or of its shards' names and hashes."""
    import hashlib

    from savla_cli.infra.store import sha256_file

    files = weight_files(path)
    if len(files) == 1 and files[0].name == WEIGHTS:
        return sha256_file(files[0])
    h = hashlib.sha256()
    for f in files:
        h.update(f"{f.name}\0{sha256_file(f)}\n".encode())
    return h.hexdigest()


def save_checkpoint(model: EagleModel, tokenizer, path) -> None:
    """savla's own layout (module docstring)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / CONFIG).write_text(json.dumps(model.cfg, indent=2) + "\n")
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, path / WEIGHTS)
    tokenizer.save_pretrained(path)


class EagleBackbone(Backbone):
    name = "eagle"

    def __init__(self, path, *, eagle_config=None, image_size: int | None = None, max_text: int | None = None):
        super().__init__()
        self.model, self.tokenizer = load_checkpoint(path, eagle_config)
        self.frozen(self.model)
        cfg = self.model.cfg
        self.image_size = int(image_size or cfg.get("image_size", 224))
        self.max_text = int(max_text or cfg.get("max_text_tokens", MAX_TEXT_TOKENS))
        self.patch = int(cfg["vision_config"].get("patch_size", 14))
        self.dim = int(cfg["text_config"]["hidden_size"])
        self.ratio = token_ratio(cfg)
        self.grid = int(self.image_size // self.patch * self.ratio)
        self.params = {
            "weights_sha256": checkpoint_sha256(path),
            "image_size": self.image_size,
            "max_text": self.max_text,
            "select_layer": cfg["select_layer"],
        }
        if self.ratio == 1.0:  # GR00T N1.5's tokens: one per patch (savla's own layout keeps its old params)
            self.params["pixel_shuffle"] = False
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
        sh = pixel_shuffle(torch.from_numpy(uv[None]).double(), self.ratio)
        uvm = sh.reshape(m, -1, 2).mean(1).numpy()
        centers = (uvm + 0.5) * np.array([W, H]) / self.image_size - 0.5
        size = np.array([W, H]) * (self.patch * g / self.grid) / self.image_size
        return TokenLayout(
            kinds=kinds, patch_centers=centers, patch_size=size, image_size=(int(H), int(W)), n_frame=len(kinds)
        )

    def _text(self, instruction: str, B: int) -> tuple[torch.Tensor, torch.Tensor]:
        ids = self.tokenizer(instruction, add_special_tokens=False)["input_ids"][: self.max_text]
        row = torch.full((self.max_text,), self.pad_id, dtype=torch.long)
        row[: len(ids)] = torch.tensor(ids, dtype=torch.long)
        mask = torch.arange(self.max_text) < len(ids)
        return row.expand(B, -1), mask.expand(B, -1)

    def _encode_frames(self, third_person, wrist, instruction):
        B = third_person.shape[0]
        size = (self.image_size, self.image_size)
        px = torch.stack(
            [
                to_model_input(third_person, size, SIGLIP_MEAN, SIGLIP_STD),
                to_model_input(wrist, size, SIGLIP_MEAN, SIGLIP_STD),
            ],
            1,
        ).flatten(0, 1)  # (2B, 3, S, S)
        ids, tmask = self._text(instruction, B)
        ids, tmask = ids.to(px.device), tmask.to(px.device)
        h = self.model(px, ids, tmask, n_images=2)  # (B, 2m + L, D)
        mask = torch.cat([torch.ones(B, 2 * self.grid * self.grid, dtype=torch.bool, device=px.device), tmask], 1)
        return (h.float() * mask[..., None]), mask

    def _move(self):
        self._place(self.model)

    def _encode_task(self, instruction):
        return torch.zeros(0, self.dim), torch.zeros(0, dtype=torch.bool)  # text rides in the frame tokens
