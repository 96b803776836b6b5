"""Specification tests for the goal encoders: frozen CLIP (tiny random model built here), the
trainable goal ResNet, the offline hashed text encoder and a dataset's precomputed language
embeddings, chosen by config keys. CLIP tests skip cleanly without `transformers`."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from benchmarks.random_clip import write_tokenizer
from models.config import config_to_dict
from models.encoders.goal import GoalImageEncoder
from models.encoders.text import HashedTextEncoder
from models.mdt.config import EncoderConfig, MDTConfig
from models.mdt.policy import MDTPolicy
from models.policy import Goal
from models.summary import parameter_breakdown
from tests.test_models_mdt import INSTR, make_obs, make_play_batch, tiny_config

pytestmark = pytest.mark.usefixtures("torch_one_thread")

PROJ = 32  # = tiny_config's goal_dim, lang_dim and transformer dim


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory) -> Path:
    """A tiny randomly initialised CLIPModel + tokenizer saved with save_pretrained."""
    pytest.importorskip("transformers")
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    d = tmp_path_factory.mktemp("tiny_clip")
    n_vocab = write_tokenizer(d)
    bos, eos = n_vocab - 2, n_vocab - 1
    cfg = CLIPConfig(
        text_config=dict(vocab_size=n_vocab, hidden_size=24, intermediate_size=48, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=40,
                         bos_token_id=bos, eos_token_id=eos, pad_token_id=eos),
        vision_config=dict(hidden_size=24, intermediate_size=48, num_hidden_layers=2,
                           num_attention_heads=2, image_size=32, patch_size=8),
        projection_dim=PROJ,
    )
    torch.manual_seed(0)
    CLIPModel(cfg).save_pretrained(d)
    CLIPTokenizer(str(d / "vocab.json"), str(d / "merges.txt")).save_pretrained(d)
    return d


@pytest.fixture(scope="module")
def clip_reference(clip_dir):
    """The saved CLIPModel itself, loaded whole, to compute embeddings independently."""
    from transformers import CLIPModel, CLIPTokenizer

    model = CLIPModel.from_pretrained(clip_dir, local_files_only=True).eval()
    return model, CLIPTokenizer.from_pretrained(clip_dir, local_files_only=True)


def clip_config(clip_dir: Path, **encoder: object) -> MDTConfig:
    """tiny_config with CLIP image and text goals from `clip_dir`."""
    cfg = tiny_config()
    fields = dict(goal_encoder="clip", lang_encoder="clip", clip_vision_path=str(clip_dir),
                  clip_text_path=str(clip_dir)) | encoder
    return dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, **fields))


# ----- the encoders themselves -------------------------------------------------------------------


def test_clip_image_encoder_equals_clipmodel_image_features(clip_dir, clip_reference) -> None:
    from models.encoders.clip import CLIPImageEncoder

    model, _ = clip_reference
    enc = CLIPImageEncoder(str(clip_dir), expected_dim=PROJ)
    x = torch.randn(3, 3, 32, 32)
    with torch.no_grad():
        ref = model.visual_projection(model.vision_model(pixel_values=x).pooler_output)
    assert enc(x).shape == (3, PROJ)
    assert torch.allclose(enc(x), ref, atol=1e-5)


def test_clip_image_encoder_resizes_to_the_tower_image_size(clip_dir) -> None:
    from models.encoders.clip import CLIPImageEncoder

    enc = CLIPImageEncoder(str(clip_dir))
    assert enc.image_size == 32
    assert enc(torch.randn(2, 3, 48, 48)).shape == (2, PROJ)


def test_clip_text_encoder_equals_clipmodel_text_features_and_caches(clip_dir, clip_reference) -> None:
    from models.encoders.clip import CLIPTextEncoder

    model, tok = clip_reference
    enc = CLIPTextEncoder(str(clip_dir), expected_dim=PROJ)
    out = enc(INSTR[:2])
    for i, text in enumerate(INSTR[:2]):
        ids = tok([text], return_tensors="pt")
        with torch.no_grad():
            ref = model.text_projection(model.text_model(**ids).pooler_output)[0]
        assert torch.allclose(out[i], ref, atol=1e-5)
    assert set(enc._cache) == set(INSTR[:2])
    assert not torch.allclose(out[0], out[1])
    assert torch.equal(enc([INSTR[1], INSTR[0]]), out.flip(0))  # order-independent, from the cache


def test_clip_towers_are_frozen_and_outside_the_state_dict(clip_dir) -> None:
    from models.encoders.clip import CLIPImageEncoder, CLIPTextEncoder

    for enc in (CLIPImageEncoder(str(clip_dir)), CLIPTextEncoder(str(clip_dir))):
        assert list(enc.parameters()) == []
        assert enc.state_dict() == {}
        assert all(not p.requires_grad for p in enc._frozen.parameters())


def test_clip_encoder_follows_module_dtype_and_device_moves(clip_dir) -> None:
    from models.encoders.clip import CLIPImageEncoder

    enc = CLIPImageEncoder(str(clip_dir)).double()
    assert enc.dtype == torch.float64
    assert enc(torch.randn(1, 3, 32, 32)).dtype == torch.float32


def test_clip_loads_from_a_single_tower_directory(clip_dir, tmp_path) -> None:
    from transformers import CLIPVisionModelWithProjection

    from models.encoders.clip import CLIPImageEncoder

    whole = CLIPImageEncoder(str(clip_dir))
    tower = CLIPVisionModelWithProjection.from_pretrained(
        clip_dir, config=_vision_config(clip_dir), local_files_only=True
    )
    tower.save_pretrained(tmp_path)
    x = torch.randn(2, 3, 32, 32)
    assert torch.allclose(CLIPImageEncoder(str(tmp_path))(x), whole(x), atol=1e-6)


def _vision_config(clip_dir: Path):
    """The vision sub-config of the saved CLIPModel, with its projection_dim."""
    from transformers import AutoConfig

    cfg = AutoConfig.from_pretrained(clip_dir, local_files_only=True)
    cfg.vision_config.projection_dim = cfg.projection_dim
    return cfg.vision_config


# ----- clear errors ------------------------------------------------------------------------------


def test_clip_without_a_path_builds_but_fails_at_first_use_naming_the_key() -> None:
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(
        cfg.encoder, goal_encoder="clip", lang_encoder="clip"))
    pol = MDTPolicy(cfg).eval()  # buildable without weights, e.g. to count parameters
    assert not pol.goal_encoder.loaded and not pol.text_encoder.loaded
    obs = make_obs(cfg, 1)
    with pytest.raises(FileNotFoundError, match="encoder.clip_vision_path is empty"):
        pol.predict_actions(obs, Goal(rgb_static=obs.rgb_static))
    with pytest.raises(FileNotFoundError, match="encoder.clip_text_path is empty"):
        pol.predict_actions(obs, Goal(lang=INSTR[:1]))
    with pytest.raises(FileNotFoundError, match="encoder.clip_vision_path is empty"):
        pol.train().compute_loss(make_play_batch(cfg, b=2))


def test_paper_clip_preset_is_within_3_percent_of_the_papers_75_1_m() -> None:
    """Paper Tab. hyperparameters: MDT 75.1 M trainable, with frozen CLIP goal encoders."""
    from models.mdt.config import PRESETS

    counts = parameter_breakdown(MDTPolicy(PRESETS["paper_clip"]()))
    assert counts["goal encoder"] == 0
    assert abs(counts["total"] / 75.1e6 - 1) < 0.03


def test_clip_with_a_missing_directory_names_path_and_key(tmp_path) -> None:
    missing = tmp_path / "no_such_clip"
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(
        cfg.encoder, lang_encoder="clip", clip_text_path=str(missing)))
    with pytest.raises(FileNotFoundError, match=r"encoder\.clip_text_path=.*no_such_clip"):
        MDTPolicy(cfg)


def test_clip_projection_dim_must_match_goal_dim(clip_dir) -> None:
    cfg = clip_config(clip_dir, goal_dim=PROJ * 2)
    with pytest.raises(ValueError, match=r"encoder.goal_dim=64 .*projection_dim 32"):
        MDTPolicy(cfg)


def test_clip_text_directory_without_tokenizer_is_a_clear_error(clip_dir, tmp_path) -> None:
    from transformers import CLIPTextModelWithProjection

    from models.encoders.clip import CLIPTextEncoder

    CLIPTextModelWithProjection(_text_config(clip_dir)).save_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match="encoder.clip_text_path=.*tokenizer"):
        CLIPTextEncoder(str(tmp_path))


def _text_config(clip_dir: Path):
    """The text sub-config of the saved CLIPModel, with its projection_dim."""
    from transformers import AutoConfig

    cfg = AutoConfig.from_pretrained(clip_dir, local_files_only=True)
    cfg.text_config.projection_dim = cfg.projection_dim
    return cfg.text_config


def test_unknown_encoder_names_are_rejected_with_the_key() -> None:
    with pytest.raises(ValueError, match="encoder.goal_encoder='vit'"):
        EncoderConfig(goal_encoder="vit")
    with pytest.raises(ValueError, match="encoder.lang_encoder='bert'"):
        EncoderConfig(lang_encoder="bert")


# ----- in the policy -----------------------------------------------------------------------------


def test_offline_defaults_stay_goal_resnet_and_hashed_text() -> None:
    pol = MDTPolicy(tiny_config())
    assert isinstance(pol.goal_encoder, GoalImageEncoder)
    assert isinstance(pol.text_encoder, HashedTextEncoder)


def test_policy_with_clip_goals_trains_with_frozen_clip(clip_dir) -> None:
    torch.manual_seed(0)
    pol = MDTPolicy(clip_config(clip_dir)).train()
    frozen_before = [p.clone() for p in pol.goal_encoder._frozen.parameters()]
    loss, logs = pol.compute_loss(make_play_batch(pol.cfg, b=3))
    assert torch.isfinite(loss) and {"loss_sm", "loss_mgf", "loss_cla"} <= set(logs)
    loss.backward()
    for name in ("goal_img_mlp", "goal_lang_mlp"):
        grads = [p.grad for p in getattr(pol.transformer, name).parameters()]
        assert all(g is not None and g.abs().sum() > 0 for g in grads), name
    assert all(p.grad is None for p in pol.goal_encoder._frozen.parameters())
    assert all(torch.equal(a, b) for a, b in zip(frozen_before, pol.goal_encoder._frozen.parameters(), strict=True))


def test_clip_adds_no_trainable_parameters(clip_dir) -> None:
    """With goal_dim == dim, frozen CLIP goals cost exactly what the shared-ResNet goal does."""
    shared = tiny_config()
    shared = dataclasses.replace(shared, encoder=dataclasses.replace(shared.encoder, goal_encoder="shared"))
    clip = parameter_breakdown(MDTPolicy(clip_config(clip_dir)))
    assert clip["goal encoder"] == 0
    assert clip["total"] == parameter_breakdown(MDTPolicy(shared))["total"]
    resnet = parameter_breakdown(MDTPolicy(tiny_config()))
    assert resnet["total"] - clip["total"] == resnet["goal encoder"] > 0


def test_clip_policy_save_load_round_trip_gives_identical_actions(clip_dir, tmp_path) -> None:
    torch.manual_seed(0)
    a = MDTPolicy(clip_config(clip_dir)).eval()
    torch.save({"config": config_to_dict(a.cfg), "weights": a.state_dict()}, tmp_path / "policy.pt")
    saved = torch.load(tmp_path / "policy.pt", weights_only=True)
    assert not any("_frozen" in k for k in saved["weights"])
    torch.manual_seed(1)
    b = MDTPolicy(MDTConfig(**saved["config"]))
    b.load_state_dict(saved["weights"])  # strict: CLIP comes from the path, not the file
    b.eval()
    obs, noise = make_obs(a.cfg, 2), torch.randn(2, 10, 7)
    img_goal = Goal(rgb_static=make_obs(a.cfg, 2, seed=5).rgb_static)
    for goal in (Goal(lang=INSTR[:2]), img_goal):
        act = a.predict_actions(obs, goal, noise)
        assert act.shape == (2, 10, 7)
        assert torch.equal(act, b.predict_actions(obs, goal, noise))


# ----- precomputed language embeddings (no text model) -------------------------------------------


def precomputed_config() -> MDTConfig:
    """tiny_config reading instructions from a precomputed table."""
    cfg = tiny_config()
    return dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, lang_encoder="precomputed"))


def test_precomputed_table_returns_the_shipped_rows_and_names_unknown_sentences() -> None:
    from models.encoders.clip import PrecomputedTextEncoder

    enc = PrecomputedTextEncoder(4)
    emb = torch.arange(12.0).reshape(3, 1, 4)  # CALVIN layout (K, 1, D)
    enc.set_embeddings(["open the drawer", "turn on the lamp", "open the drawer"], emb)
    assert enc.keys.shape == (2,) and enc.table.shape == (2, 4)  # duplicate kept once
    out = enc(["turn on the lamp", "open the drawer"])
    assert torch.equal(out, torch.stack([emb[1, 0], emb[0, 0]]))
    with pytest.raises(KeyError, match="'close the drawer' has no precomputed embedding"):
        enc(["close the drawer"])
    with pytest.raises(ValueError, match="encoder.lang_dim=4"):
        enc.set_embeddings(["a"], torch.zeros(1, 5))


def test_precomputed_policy_trains_and_round_trips_its_table(tmp_path) -> None:
    torch.manual_seed(0)
    a = MDTPolicy(precomputed_config())
    g = torch.Generator().manual_seed(3)
    a.set_lang_embeddings(INSTR, torch.randn(len(INSTR), 1, a.cfg.encoder.lang_dim, generator=g))
    loss, _ = a.train().compute_loss(make_play_batch(a.cfg, b=3))
    loss.backward()
    assert torch.isfinite(loss)
    torch.save(a.state_dict(), tmp_path / "policy.pt")
    torch.manual_seed(1)
    b = MDTPolicy(precomputed_config())  # empty table until the weights are loaded
    b.load_state_dict(torch.load(tmp_path / "policy.pt", weights_only=True))
    a.eval(), b.eval()
    obs, goal, noise = make_obs(a.cfg, 2), Goal(lang=INSTR[1:3]), torch.randn(2, 10, 7)
    assert torch.equal(a.predict_actions(obs, goal, noise), b.predict_actions(obs, goal, noise))


def test_set_lang_embeddings_needs_the_precomputed_encoder() -> None:
    with pytest.raises(ValueError, match="encoder.lang_encoder='precomputed'"):
        MDTPolicy(tiny_config()).set_lang_embeddings(INSTR, torch.zeros(4, 32))


def test_shipped_calvin_embeddings_feed_the_precomputed_table(tmp_path) -> None:
    """A CALVIN split's language.emb and validation embeddings.npy become the policy's table."""
    import numpy as np

    from platform.config.calvin import CalvinDataConfig
    from platform.data.calvin import CalvinDataset
    from platform.data.lang_embeddings import shipped_lang_embeddings
    from tests.fixtures.calvin_official import write_official_calvin_split

    split = write_official_calvin_split(tmp_path, image_size=24, gripper_size=12, tactile_size=(8, 6))
    ds = CalvinDataset(CalvinDataConfig(path=str(split["root"]), use_cache=False))
    texts, emb = shipped_lang_embeddings(ds)
    val = np.load(split["root"] / "validation" / "lang_annotations" / "embeddings.npy", allow_pickle=True).item()
    assert texts == ds.lang_text + [v["ann"][0] for v in val.values()]
    assert emb.shape == (len(texts), 384)
    assert np.array_equal(emb[: len(ds.lang_text)], ds.lang_embeddings()[:, 0])
    assert np.array_equal(emb[-1], next(reversed(val.values()))["emb"][0, 0])

    cfg = precomputed_config()
    cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, lang_dim=384))
    pol = MDTPolicy(cfg)
    pol.set_lang_embeddings(texts, emb)
    got = pol.text_encoder([ds.lang_text[0]])
    assert torch.equal(got[0], torch.from_numpy(emb[0]))  # first occurrence of a sentence wins
