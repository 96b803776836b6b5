"""Frozen CLIP goal encoders (paper Tab. hyperparameters: ViT-B/16 image goals, ViT-B/32 text).

Built on Hugging Face `transformers` (optional extra `clip`; open_clip needs torchvision, which
does not load beside the CPU torch here). Weights come only from a local directory written by
`save_pretrained`, either a whole `CLIPModel` or one tower (`CLIPVisionModelWithProjection` /
`CLIPTextModelWithProjection`); nothing is ever downloaded (`local_files_only=True`).

The CLIP model is kept outside the module tree: it is frozen, so it adds no trainable
parameters, it is not in `state_dict()` (a checkpoint carries only the path in its config, not
~150 M frozen weights), and `.to()` still moves it (see `_apply`).

Shapes: images normalised float (B, 3, H, W) with CLIP's mean/std (what `preprocess_images`
gives), resized here to the tower's `image_size`; output (B, projection_dim).

`PrecomputedTextEncoder` needs no model at all: it looks instructions up in the embeddings a
dataset ships beside its annotations (CALVIN: `lang_clip_ViTB32/auto_lang_ann.npy`).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import nn


def _require_transformers(key: str) -> None:
    """Fail clearly when the optional `transformers` package is absent."""
    try:
        import transformers  # noqa: F401
    except ImportError as err:
        raise ImportError(
            f"{key} needs the optional package transformers: pip install 'transformers>=4.40' "
            "(pyproject extra 'clip')"
        ) from err


def _missing_message(key: str, what: str) -> str:
    """The error text for an empty weights path, naming the config key."""
    return (f"{key} is empty: {what} needs a local CLIP directory written by transformers' "
            "save_pretrained (no downloads)")


def _check_dir(path: str, key: str, what: str) -> None:
    """Raise a FileNotFoundError naming the config key unless `path` is a local directory."""
    if not os.path.isdir(path):
        raise FileNotFoundError(f"{key}={path!r}: no such directory ({what} needs local CLIP weights)")
    if not os.path.isfile(os.path.join(path, "config.json")):
        raise FileNotFoundError(f"{key}={path!r}: no config.json there (not a save_pretrained directory)")


@contextlib.contextmanager
def _quiet_transformers() -> Iterator[None]:
    """Silence transformers' load report and progress bars (expected unused-tower keys)."""
    from transformers.utils import logging as hf_logging

    level = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        hf_logging.set_verbosity(level)
        hf_logging.enable_progress_bar()


def _load_tower(path: str, key: str, tower: str) -> nn.Module:
    """Load the vision or text tower with its projection from a CLIPModel or single-tower directory."""
    from transformers import AutoConfig, CLIPTextModelWithProjection, CLIPVisionModelWithProjection

    cls = CLIPVisionModelWithProjection if tower == "vision" else CLIPTextModelWithProjection
    with _quiet_transformers():
        cfg = AutoConfig.from_pretrained(path, local_files_only=True)
        if cfg.model_type == "clip":
            # a whole CLIPModel: its towers' weight names match the *WithProjection classes,
            # but projection_dim lives on the parent config
            sub = cfg.vision_config if tower == "vision" else cfg.text_config
            sub.projection_dim = cfg.projection_dim
            model = cls.from_pretrained(path, config=sub, local_files_only=True)
        elif cfg.model_type == f"clip_{tower}_model":
            model = cls.from_pretrained(path, local_files_only=True)
        else:
            raise ValueError(
                f"{key}={path!r}: config.json model_type {cfg.model_type!r} is not a CLIP "
                f"model ('clip' or 'clip_{tower}_model')"
            )
    model.eval()
    model.requires_grad_(False)
    return model


def _check_dim(model: nn.Module, expected: int | None, path: str, key: str, dim_key: str) -> int:
    """The tower's projection_dim; ValueError naming both keys if it differs from `expected`."""
    dim = int(model.config.projection_dim)
    if expected is not None and dim != expected:
        raise ValueError(f"{dim_key}={expected} but the CLIP model at {key}={path!r} has projection_dim {dim}")
    return dim


class _FrozenCLIP(nn.Module):
    """Base: holds a frozen transformers model outside the module tree and moves it along.

    With an empty path nothing is loaded: the module can be built (to count parameters, or to
    load a checkpoint whose config names no weights) and raises, naming the config key, the
    first time it is called.
    """

    def _set_frozen(self, model: nn.Module | None, missing: str = "") -> None:
        """Store `model` unregistered: not in parameters() or state_dict(), always in eval mode."""
        object.__setattr__(self, "_frozen", model)
        self._missing = missing

    def _model(self) -> nn.Module:
        """The frozen model; FileNotFoundError naming the config key if no weights were given."""
        if self._frozen is None:
            raise FileNotFoundError(self._missing)
        return self._frozen

    def _apply(self, fn: Callable, recurse: bool = True) -> nn.Module:  # type: ignore[override]
        """Apply .to()/.cuda()/.float() to the hidden frozen model too."""
        if self._frozen is not None:
            self._frozen._apply(fn)
        return super()._apply(fn, recurse)

    def digest(self) -> str:
        """sha256 of the frozen weights: what a cache of this encoder's outputs is keyed by."""
        from models.policy import weights_digest

        if getattr(self, "_digest", None) is None:
            self._digest = weights_digest(self._model())
        return self._digest

    @property
    def loaded(self) -> bool:
        """Whether frozen weights were loaded (False for an empty path)."""
        return self._frozen is not None

    @property
    def device(self) -> torch.device:
        """Device of the frozen weights."""
        return next(self._model().parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the frozen weights (inputs are cast to it)."""
        return next(self._model().parameters()).dtype


def _unloaded_dim(expected_dim: int | None, key: str) -> int:
    """The output width of an encoder built without weights (it must come from the config)."""
    if expected_dim is None:
        raise ValueError(f"{key} is empty and no expected_dim was given")
    return expected_dim


class CLIPImageEncoder(_FrozenCLIP):
    """Frozen CLIP image tower: normalised images (B, 3, H, W) -> image embeddings (B, projection_dim)."""

    def __init__(
        self, path: str, expected_dim: int | None = None, key: str = "encoder.clip_vision_path",
        dim_key: str = "encoder.goal_dim",
    ) -> None:
        super().__init__()
        if not path:
            self.dim, self.image_size = _unloaded_dim(expected_dim, key), 0
            self._set_frozen(None, _missing_message(key, "goal_encoder='clip'"))
            return
        _check_dir(path, key, "goal_encoder='clip'")
        _require_transformers(key)
        model = _load_tower(path, key, "vision")
        self.dim = _check_dim(model, expected_dim, path, key, dim_key)
        self.image_size = int(model.config.image_size)
        self._set_frozen(model)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) CLIP-normalised float -> (B, dim) float32 (CLIP image_embeds, not unit-norm)."""
        model = self._model()
        x = images.to(self.device, self.dtype)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bicubic", align_corners=False)
        return model(pixel_values=x).image_embeds.float()


class CLIPTextEncoder(_FrozenCLIP):
    """Frozen CLIP text tower: B instructions -> (B, projection_dim); each sentence embedded once."""

    def __init__(
        self, path: str, expected_dim: int | None = None, key: str = "encoder.clip_text_path",
        dim_key: str = "encoder.lang_dim",
    ) -> None:
        super().__init__()
        self._cache: dict[str, torch.Tensor] = {}
        if not path:
            self.dim = _unloaded_dim(expected_dim, key)
            self._set_frozen(None, _missing_message(key, "lang_encoder='clip'"))
            return
        _check_dir(path, key, "lang_encoder='clip'")
        _require_transformers(key)
        from transformers import CLIPTokenizer

        has = {f for f in ("vocab.json", "merges.txt", "tokenizer.json") if os.path.isfile(os.path.join(path, f))}
        if not ({"vocab.json", "merges.txt"} <= has or "tokenizer.json" in has):
            # transformers would silently build an empty tokenizer here
            raise FileNotFoundError(
                f"{key}={path!r}: no CLIP tokenizer there (vocab.json + merges.txt or tokenizer.json)"
            )
        model = _load_tower(path, key, "text")
        self.dim = _check_dim(model, expected_dim, path, key, dim_key)
        try:
            with _quiet_transformers():
                self.tokenizer = CLIPTokenizer.from_pretrained(path, local_files_only=True)
        except (OSError, ValueError, TypeError) as err:
            raise FileNotFoundError(
                f"{key}={path!r}: no CLIP tokenizer there (vocab.json + merges.txt): {err}"
            ) from err
        self.max_length = int(model.config.max_position_embeddings)
        self._set_frozen(model)

    @torch.no_grad()
    def _embed(self, texts: list[str]) -> torch.Tensor:
        """Tokenise and embed sentences -> (B, dim) float32 on the model's device."""
        enc = self.tokenizer(
            texts, padding=True, truncation=True, max_length=self.max_length, return_tensors="pt"
        )
        enc = {k: v.to(self.device) for k, v in enc.items()}
        return self._model()(**enc).text_embeds.float()

    @torch.no_grad()
    def forward(self, texts: list[str]) -> torch.Tensor:
        """B sentences -> (B, dim) float32; each unseen sentence is embedded once and cached.

        One sentence per call (no padding): its embedding never depends on the batch it first
        came in, so actions are reproducible across processes.
        """
        self._model()  # no weights: fail here, naming the config key
        if not texts:
            return torch.zeros(0, self.dim, device=self.device)
        out = []
        for t in texts:
            v = self._cache.get(t)
            if v is None or v.device != self.device:
                v = self._cache[t] = self._embed([t])[0]
            out.append(v)
        return torch.stack(out)

    def clear_cache(self) -> None:
        """Drop cached sentence embeddings."""
        self._cache.clear()




def sentence_key(text: str) -> int:
    """Stable signed 63-bit key of an instruction (sha1 of the stripped text), for int64 buffers."""
    return int.from_bytes(hashlib.sha1(text.strip().encode("utf-8")).digest()[:8], "little") >> 1


class PrecomputedTextEncoder(nn.Module):
    """Instruction -> embedding looked up in a table a dataset ships (CALVIN's lang_clip_ViTB32).

    The table (K sentences) lives in two buffers, so a checkpoint carries it and evaluation
    needs no text model: `keys` (K,) int64 sentence keys and `table` (K, dim) float32. It is
    filled by `set_embeddings` before training; a sentence missing from it is an error.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.register_buffer("keys", torch.zeros(0, dtype=torch.int64))
        self.register_buffer("table", torch.zeros(0, dim))
        self._index: dict[int, int] = {}

    def set_embeddings(self, texts: list[str], embeddings: torch.Tensor) -> None:
        """Store K sentences and their (K, dim) or CALVIN-style (K, 1, dim) embeddings (duplicates kept once)."""
        emb = torch.as_tensor(embeddings, dtype=torch.float32)
        if emb.ndim == 3 and emb.shape[1] == 1:
            emb = emb[:, 0]
        if emb.ndim != 2 or emb.shape != (len(texts), self.dim):
            raise ValueError(
                f"precomputed language embeddings: expected ({len(texts)}, {self.dim}) for "
                f"{len(texts)} sentences and encoder.lang_dim={self.dim}, got {tuple(emb.shape)}"
            )
        rows: dict[int, int] = {}
        for i, t in enumerate(texts):
            rows.setdefault(sentence_key(t), i)
        order = list(rows.values())
        self.keys = torch.tensor(list(rows), dtype=torch.int64, device=self.table.device)
        self.table = emb[order].to(self.table.device)
        self._index = {k: i for i, k in enumerate(rows)}

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args, **kwargs) -> None:  # type: ignore[override]
        """Resize the buffers to the checkpoint's table before loading it."""
        for name in ("keys", "table"):
            value = state_dict.get(prefix + name)
            if value is not None:
                setattr(self, name, torch.empty_like(value, device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._index = {int(k): i for i, k in enumerate(self.keys.tolist())}

    def forward(self, texts: list[str]) -> torch.Tensor:
        """B sentences -> (B, dim) float32 rows of the table."""
        rows = []
        for t in texts:
            row = self._index.get(sentence_key(t))
            if row is None:
                raise KeyError(
                    f"instruction {t!r} has no precomputed embedding ({len(self._index)} known); "
                    "encoder.lang_encoder='precomputed' needs the dataset's embeddings of every "
                    "training and evaluation sentence (set_lang_embeddings)"
                )
            rows.append(row)
        return self.table[torch.tensor(rows, dtype=torch.long, device=self.table.device)]


__all__ = ["CLIPImageEncoder", "CLIPTextEncoder", "PrecomputedTextEncoder", "sentence_key"]
