"""Language embeddings a CALVIN-format dataset ships, for `encoder.lang_encoder: precomputed`.

CALVIN ships one folder per text model beside `lang_annotations/` (e.g. `lang_clip_ViTB32/`):
`<split>/<folder>/auto_lang_ann.npy` holds `language.emb` (N, 1, D) row-aligned with
`language.ann`, and `validation/<folder>/embeddings.npy` is a dict
`{task: {"emb": (n, 1, D), "ann": [sentences]}}` with the held-out evaluation sentences.
Select the folder with `data.calvin.lang_folder`; the play table's collector writes the offline
hashed encoder's embeddings into its `language.emb`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .cache import CalvinFormatError
from .errors import load_pickled_npy


def read_validation_embeddings(path: Path) -> tuple[list[str], np.ndarray]:
    """Sentences and (K, D) embeddings of a CALVIN `validation/<folder>/embeddings.npy`."""
    data = load_pickled_npy(path, "a pickled dict {task: {'emb', 'ann'}}")
    if not isinstance(data, dict):
        raise CalvinFormatError(f"{path}: expected a pickled dict {{task: {{'emb', 'ann'}}}}")
    texts: list[str] = []
    rows: list[np.ndarray] = []
    for task, entry in data.items():
        if not isinstance(entry, dict) or "emb" not in entry or "ann" not in entry:
            raise CalvinFormatError(f"{path}: task {task!r} needs keys 'emb' and 'ann'")
        emb = np.asarray(entry["emb"], dtype=np.float32).reshape(-1, np.shape(entry["emb"])[-1])
        ann = [entry["ann"]] if isinstance(entry["ann"], str) else list(entry["ann"])
        if len(emb) == len(ann):
            pairs = zip(ann, emb, strict=True)
        elif len(emb) == 1 and ann:  # one embedding per task: it belongs to ann[0] (as CALVIN's MCIL reads it)
            pairs = zip(ann[:1], emb, strict=True)
        else:
            raise CalvinFormatError(f"{path}: task {task!r} has {len(emb)} embeddings for {len(ann)} sentences")
        for text, vec in pairs:
            texts.append(str(text))
            rows.append(vec)
    dim = rows[0].shape[-1] if rows else 0
    return texts, (np.stack(rows) if rows else np.zeros((0, dim), dtype=np.float32))


def shipped_lang_embeddings(dataset) -> tuple[list[str], np.ndarray]:
    """Training annotations' `language.emb` plus, when present, the validation sentences': (K, D)."""
    if not hasattr(dataset, "lang_embeddings"):
        raise ValueError(
            f"encoder.lang_encoder='precomputed' needs a CALVIN-format dataset that ships language "
            f"embeddings; {type(dataset).__name__} does not"
        )
    texts = list(dataset.lang_text)
    emb = np.asarray(dataset.lang_embeddings(), dtype=np.float32)
    emb = emb.reshape(len(texts), emb.shape[-1])
    val = Path(dataset.cfg.path) / "validation" / dataset.cfg.lang_folder / "embeddings.npy"
    if val.is_file():
        val_texts, val_emb = read_validation_embeddings(val)
        if len(val_texts) and val_emb.shape[-1] != emb.shape[-1]:
            raise CalvinFormatError(
                f"{val}: embedding width {val_emb.shape[-1]} differs from the training annotations' {emb.shape[-1]}"
            )
        texts += val_texts
        emb = np.concatenate([emb, val_emb]) if len(val_texts) else emb
    return texts, emb


__all__ = ["read_validation_embeddings", "shipped_lang_embeddings"]
