"""open_clip models for grounding: the project's own small CLIP, offline loading, text / image / dense features.

The default model is ``defcorn-vit-96`` (``model_configs/defcorn-vit-96.json``, registered with open_clip
on import: a 96 px ViT with 8 px patches, a 3-layer text tower, open_clip's standard tokenizer), trained
on the env's renders (``train_clip``) and shipped as ``assets/clip/`` in open_clip's ``local-dir:`` form::

    assets/clip/
      open_clip_config.json        {"model_cfg": {...}, "preprocess_cfg": {...}}
      open_clip_model.safetensors  the state dict

``load_clip`` never touches the network: hub names and pretrained tags are looked up in the local
Hugging Face / open_clip caches only, and a miss raises ``ClipWeightsError`` at once.

Dense features follow MaskCLIP: the last ViT block's query-key attention is replaced by its value path
(value projection, output projection), keeping the block's residual and MLP; the patch tokens then go
through ``ln_post`` and the visual projection and are upsampled bilinearly to the image.
"""
from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _triton_would_crash() -> bool:
    """Whether importing triton would crash this process: its LLVM clashes with the libLLVM that Mesa's
    llvmpipe (software EGL / OSMesa rendering) loads, and the import segfaults once that is in memory."""
    if "triton" in sys.modules or not os.path.exists("/proc/self/maps"):
        return False
    with open("/proc/self/maps") as maps:
        return any("libLLVM" in line for line in maps)


if _triton_would_crash():
    # open_clip -> torchvision -> torch._dynamo imports triton when it can; torch runs without it (only
    # torch.compile's GPU kernels need it, and nothing here compiles).
    sys.modules["triton"] = None

try:
    import open_clip
    import torch
    import torch.nn.functional as F
    from open_clip.transformer import ResidualAttentionBlock, VisionTransformer
except ImportError as err:  # pragma: no cover - depends on the install
    raise ImportError("defcorn_agent.grounding.clip needs open-clip-torch: pip install -e '.[clip]'") from err

from defcorn_agent.errors import DefcornAgentError
from defcorn_env.paths import ASSETS_DIR

MODEL_NAME = "defcorn-vit-96"
CONFIG_DIR = Path(__file__).resolve().parent / "model_configs"
SHIPPED_MODEL = ASSETS_DIR / "clip"
CONFIG_FILE, WEIGHTS_FILE = "open_clip_config.json", "open_clip_model.safetensors"
PREPROCESS_CFG = {"mean": list(open_clip.OPENAI_DATASET_MEAN), "std": list(open_clip.OPENAI_DATASET_STD),
                  "interpolation": "bilinear", "resize_mode": "squash"}
"""How ``ClipModel`` prepares images (and what ``export_clip`` writes): squash-resize, OpenAI mean/std."""

open_clip.add_model_config(CONFIG_DIR)


class ClipError(DefcornAgentError):
    """Base class of the errors this module raises on purpose."""


class ClipWeightsError(ClipError):
    """A CLIP model or its weights cannot be found offline, or its folder is incomplete or corrupted."""


class ClipInputError(ClipError, ValueError):
    """Images or phrases of the wrong type, shape or dtype."""


class ClipUnsupportedError(ClipError):
    """The model's image tower has no MaskCLIP value path (dense features need an open_clip ViT)."""


def default_model_cfg() -> dict:
    """The ``defcorn-vit-96`` open_clip model config (embed_dim, vision_cfg, text_cfg) as a dict."""
    return json.loads((CONFIG_DIR / f"{MODEL_NAME}.json").read_text())


def small_model_cfg() -> dict:
    """A small variant of ``default_model_cfg()`` for CPU runs and tests: 64 px, 2 + 2 narrow layers."""
    return {"embed_dim": 64,
            "vision_cfg": {"image_size": 64, "patch_size": 8, "width": 96, "head_width": 48, "layers": 2, "pool_type": "avg"},
            "text_cfg": {"context_length": 24, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 2}}


def create_clip(model_cfg: dict | None = None, device: str = "cpu") -> "open_clip.CLIP":
    """A randomly initialised open_clip CLIP of ``model_cfg`` (default ``default_model_cfg()``), made by
    ``open_clip.create_model`` from the registered ``defcorn-vit-96`` with the config's keys overriding."""
    return open_clip.create_model(MODEL_NAME, device=device, force_preprocess_cfg=PREPROCESS_CFG, **(model_cfg or {}))


def tokenizer_for(model: "open_clip.CLIP"):
    """open_clip's standard tokenizer at ``model``'s context length (what ``create_clip`` models use)."""
    return open_clip.get_tokenizer(MODEL_NAME, context_length=model.context_length)


# ------------------------------------------------------------------------------ torch-level pieces
def preprocess(model: "open_clip.CLIP", images: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, *size) float, bilinearly resized and normalised as the model expects."""
    cfg = model.visual.preprocess_cfg
    x = images.permute(0, 3, 1, 2).float() / 255.0
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(cfg["mean"], device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
    std = torch.tensor(cfg["std"], device=x.device, dtype=x.dtype).view(1, 3, 1, 1)
    return (x - mean) / std


def dense_size(model: "open_clip.CLIP", height: int, width: int) -> tuple[int, int]:
    """The input size dense features use for an H x W image: the aspect kept, the short side at the
    model's image size, both sides whole multiples of the patch size."""
    short = min(model.visual.image_size)
    patch = model.visual.patch_size[0]
    scale = short / min(height, width)
    return tuple(max(1, round(s * scale / patch)) * patch for s in (height, width))


def _check_dense(visual) -> None:
    if not (isinstance(visual, VisionTransformer) and visual.attn_pool is None
            and isinstance(visual.transformer.resblocks[-1], ResidualAttentionBlock)
            and getattr(visual.transformer, "batch_first", True)):  # open_clip 4 dropped the flag: always batch first
        raise ClipUnsupportedError(f"dense features need an open_clip VisionTransformer with standard blocks and no "
                                   f"attentional pooling, got {type(visual).__name__}")


def dense_tokens(model: "open_clip.CLIP", x: torch.Tensor) -> torch.Tensor:
    """MaskCLIP patch features: (B, 3, h, w) preprocessed, h and w multiples of the patch size ->
    (B, h / patch, w / patch, D), not normalised (differentiable; the positional embedding is resized
    bicubically when the patch grid differs from the model's)."""
    visual = model.visual
    _check_dense(visual)
    tokens = visual.conv1(x)  # (B, C, gh, gw)
    b, c, gh, gw = tokens.shape
    tokens = tokens.flatten(2).transpose(1, 2)
    pos = visual.positional_embedding.to(tokens.dtype)
    grid = visual.grid_size
    if (gh, gw) != tuple(grid):
        patch_pos = pos[1:].reshape(1, grid[0], grid[1], c).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(patch_pos, size=(gh, gw), mode="bicubic", align_corners=False)
        pos = torch.cat([pos[:1], patch_pos.permute(0, 2, 3, 1).reshape(gh * gw, c)])
    cls = visual.class_embedding.to(tokens.dtype).expand(b, 1, c)
    h = visual.ln_pre(torch.cat([cls, tokens], dim=1) + pos)
    blocks = visual.transformer.resblocks
    for block in blocks[:-1]:
        h = block(h)
    last = blocks[-1]
    value = F.linear(last.ln_1(h), last.attn.in_proj_weight[2 * c:], last.attn.in_proj_bias[2 * c:])
    h = h + last.ls_1(last.attn.out_proj(value))
    h = h + last.ls_2(last.mlp(last.ln_2(h)))
    out = visual.ln_post(h[:, 1:]) @ visual.proj
    return out.reshape(b, gh, gw, -1)


# ------------------------------------------------------------------------------------- the model
def _check_images(images) -> np.ndarray:
    if not isinstance(images, np.ndarray) or images.dtype != np.uint8:
        raise ClipInputError(f"images must be a uint8 numpy array, got {type(images).__name__} "
                             f"{getattr(images, 'dtype', '')}".rstrip())
    if images.ndim != 4 or images.shape[-1] != 3 or min(images.shape[:3]) < 1:
        raise ClipInputError(f"images must have shape (V, H, W, 3) with V, H, W >= 1, got {images.shape}")
    return images


class ClipModel:
    """An open_clip CLIP model with its tokenizer; numpy in, L2-normalised numpy float32 out."""

    def __init__(self, model: "open_clip.CLIP", tokenizer, device: str | torch.device = "cpu", source: str = ""):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.tokenizer = tokenizer
        self.source = source
        self.image_size = tuple(model.visual.image_size)
        self.embed_dim = int(model.visual.output_dim)

    def __repr__(self) -> str:
        return f"ClipModel({self.source!r}, image_size={self.image_size}, embed_dim={self.embed_dim}, device={self.device})"

    def encode_text(self, phrases: Sequence[str]) -> np.ndarray:
        """(T,) phrases -> (T, D) unit rows."""
        if isinstance(phrases, str) or not isinstance(phrases, Sequence) or not phrases \
                or not all(isinstance(p, str) for p in phrases):
            raise ClipInputError(f"phrases must be a non-empty list of strings, got {phrases!r}")
        with torch.inference_mode():
            tokens = self.tokenizer(list(phrases)).to(self.device)
            return self.model.encode_text(tokens, normalize=True).float().cpu().numpy()

    def encode_image(self, images: np.ndarray) -> np.ndarray:
        """(V, H, W, 3) uint8 -> (V, D) unit rows (each image squash-resized to the model's size)."""
        images = _check_images(images)
        with torch.inference_mode():
            x = preprocess(self.model, torch.from_numpy(images).to(self.device), self.image_size)
            return self.model.encode_image(x, normalize=True).float().cpu().numpy()

    def dense_features(self, images: np.ndarray) -> np.ndarray:
        """(V, H, W, 3) uint8 -> (V, H, W, D) float32, unit vectors per pixel (MaskCLIP, module docstring).

        Each image is resized to ``dense_size`` (aspect kept), encoded to a patch grid, and the grid is
        upsampled bilinearly back to H x W. Raises ClipUnsupportedError for non-ViT image towers.
        """
        images = _check_images(images)
        _check_dense(self.model.visual)
        v, h, w, _ = images.shape
        with torch.inference_mode():
            x = preprocess(self.model, torch.from_numpy(images).to(self.device), dense_size(self.model, h, w))
            grid = dense_tokens(self.model, x).permute(0, 3, 1, 2).float()
            pixels = F.interpolate(grid, size=(h, w), mode="bilinear", align_corners=False)
            return F.normalize(pixels, dim=1).permute(0, 2, 3, 1).cpu().numpy()


# ------------------------------------------------------------------------------------------ loading
def _load_folder(folder: Path, device: str) -> ClipModel:
    """An open_clip ``local-dir:`` folder (config + weights), checked before open_clip reads it."""
    if not folder.is_dir():
        raise ClipWeightsError(f"no CLIP model folder at {folder}")
    config_path = folder / CONFIG_FILE
    if not config_path.is_file():
        raise ClipWeightsError(f"{folder} is not an open_clip model folder: {CONFIG_FILE} is missing")
    try:
        config = json.loads(config_path.read_text())
    except (OSError, ValueError) as exc:
        raise ClipWeightsError(f"corrupted {config_path}: {exc}") from exc
    if not isinstance(config, dict) or not isinstance(config.get("model_cfg"), dict):
        raise ClipWeightsError(f"{config_path} has no 'model_cfg' object")
    if not any(any(folder.glob(pattern)) for pattern in ("*.safetensors", "*.bin", "*.pth")):
        raise ClipWeightsError(f"no weights in {folder} (expected {WEIGHTS_FILE})")
    spec = f"local-dir:{folder}"
    try:
        model = open_clip.create_model(spec, device=device)
        tokenizer = open_clip.get_tokenizer(spec)
    except Exception as exc:  # open_clip / safetensors / torch raise many types for unreadable or mismatched files
        raise ClipWeightsError(f"could not load the CLIP model in {folder}: {exc}") from exc
    return ClipModel(model, tokenizer, device, spec)


def _hub_cache_file(repo_id: str, filenames: Sequence[str]) -> str | None:
    """The first of ``filenames`` of ``repo_id`` in the local Hugging Face cache, or None (no network)."""
    from huggingface_hub import try_to_load_from_cache

    for name in filenames:
        path = try_to_load_from_cache(repo_id, name)
        if isinstance(path, str):
            return path
    return None


def _not_cached(what: str) -> ClipWeightsError:
    return ClipWeightsError(f"{what} is not in the local cache and nothing is downloaded at run time: fetch it "
                            "on a machine with network access (e.g. `hf download REPO`) and copy the Hugging Face "
                            "cache over, or pass a local open_clip folder")


def _load_hub(repo_id: str, device: str) -> ClipModel:
    config = _hub_cache_file(repo_id, [CONFIG_FILE])
    weights = _hub_cache_file(repo_id, [WEIGHTS_FILE, "open_clip_pytorch_model.bin"])
    if config is None or weights is None or Path(config).parent != Path(weights).parent:
        raise _not_cached(f"hf-hub:{repo_id}")
    return _load_folder(Path(config).parent, device)


def _pretrained_file(name: str, tag: str) -> tuple[str, dict]:
    """(local weights file, pretrained cfg) of an open_clip pretrained tag, from the caches only."""
    cfg = open_clip.get_pretrained_cfg(name, tag)
    if not cfg:
        raise ClipWeightsError(f"unknown pretrained tag {tag!r} for {name}; known: "
                               f"{open_clip.list_pretrained_tags_by_model(name)}")
    if cfg.get("hf_hub"):
        repo_id, filename = os.path.split(cfg["hf_hub"])
        names = [filename[:-4] + ".safetensors", filename] if filename else [WEIGHTS_FILE, "open_clip_pytorch_model.bin"]
        path = _hub_cache_file(repo_id, names)
    else:
        candidate = Path("~/.cache/clip").expanduser() / os.path.basename(cfg.get("url", ""))
        path = str(candidate) if candidate.is_file() else None
    if path is None:
        raise _not_cached(f"open_clip weights {name}:{tag}")
    return path, cfg


def _load_named(name: str, pretrained: str | None, device: str) -> ClipModel:
    if name not in open_clip.list_models():
        raise ClipWeightsError(f"unknown CLIP spec {name!r}: expected None (the shipped model), a folder, "
                               "'local-dir:PATH', 'hf-hub:ORG/REPO' or 'MODEL:TAG' / 'MODEL:WEIGHTS_FILE' with MODEL "
                               "one of open_clip.list_models()")
    if not pretrained:
        raise ClipWeightsError(f"{name} names no weights: use '{name}:TAG' with a tag of "
                               f"{open_clip.list_pretrained_tags_by_model(name)} or '{name}:/path/to/weights'")
    if os.path.isfile(pretrained):
        path, preprocess_cfg = pretrained, {}
    else:
        path, tag_cfg = _pretrained_file(name, pretrained)
        preprocess_cfg = {k: tag_cfg[k] for k in ("mean", "std", "interpolation", "resize_mode") if k in tag_cfg}
    try:
        model = open_clip.create_model(name, pretrained=path, device=device, force_preprocess_cfg=preprocess_cfg)
        tokenizer = open_clip.get_tokenizer(name)
    except Exception as exc:  # as in _load_folder
        raise ClipWeightsError(f"could not load {name} from {path}: {exc}") from exc
    return ClipModel(model, tokenizer, device, f"{name}:{pretrained}")


def load_clip(spec: str | Path | None = None, device: str = "cpu") -> ClipModel:
    """Load a CLIP model offline.

    ``spec``: None -> the shipped ``assets/clip``; a ``Path``, an existing folder or ``"local-dir:PATH"``
    -> that open_clip folder; ``"hf-hub:ORG/REPO"`` -> that repo from the local Hugging Face cache;
    ``"MODEL:TAG"`` (e.g. ``"ViT-B-32:laion2b_s34b_b79k"``) -> an open_clip pretrained tag from the local
    caches; ``"MODEL:/path/weights.safetensors"`` -> that model with a local weights file.
    Raises ClipWeightsError, without any network access, when the model is not there or cannot be read.
    """
    if spec is None or isinstance(spec, Path):
        return _load_folder(Path(spec) if spec is not None else SHIPPED_MODEL, device)
    spec = str(spec)
    if spec.startswith("local-dir:"):
        return _load_folder(Path(spec.removeprefix("local-dir:")), device)
    if spec.startswith("hf-hub:"):
        return _load_hub(spec.removeprefix("hf-hub:"), device)
    if Path(spec).is_dir():
        return _load_folder(Path(spec), device)
    name, _, pretrained = spec.partition(":")
    return _load_named(name, pretrained or None, device)
