"""The grounding CLIP: open_clip config, features, input checks, offline loading, data and training."""
import json
import time

import numpy as np
import pytest

clip = pytest.importorskip("defcorn_agent.grounding.clip")
from defcorn_agent.grounding import clip_data, train_clip as tc  # noqa: E402

TINY = {"embed_dim": 32,
        "vision_cfg": {"image_size": 32, "patch_size": 8, "width": 32, "head_width": 16, "layers": 2, "pool_type": "avg"},
        "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 16, "heads": 2, "layers": 1}}


def _tiny_model(seed=0):
    import torch

    torch.manual_seed(seed)
    model = clip.create_clip(TINY)
    return clip.ClipModel(model, clip.tokenizer_for(model), "cpu", "tiny")


@pytest.fixture(scope="module")
def tiny():
    return _tiny_model()


@pytest.fixture(scope="module")
def scenes():
    """(train, test) datasets of a few rendered scenes."""
    train = clip_data.generate_clip_data(clip_data.ClipDataConfig(render_size=(96, 168), view_size=(48, 84),
                                                                  crop_size=32, min_crop_pixels=30), scenes=5, seed=0)
    test = clip_data.generate_clip_data(clip_data.ClipDataConfig(render_size=(96, 168), view_size=(48, 84), crop_size=32,
                                                                 min_crop_pixels=30, split="test"), scenes=2, seed=1)
    return train, test


def test_default_config_is_registered_with_open_clip_and_builds():
    assert clip.MODEL_NAME in clip.open_clip.list_models()
    model = clip.create_clip()
    assert tuple(model.visual.image_size) == (96, 96) and tuple(model.visual.patch_size) == (8, 8)
    assert model.visual.output_dim == clip.default_model_cfg()["embed_dim"]
    assert sum(p.numel() for p in model.parameters()) < 8e6  # a few MB in float16


def test_features_have_the_documented_shapes_and_unit_norm(tiny):
    text = tiny.encode_text(["the shiny red mug", "a bowl"])
    assert text.shape == (2, 32) and text.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(text, axis=1), 1, atol=1e-5)
    images = np.random.default_rng(0).integers(0, 256, (3, 20, 36, 3), dtype=np.uint8)
    assert tiny.encode_image(images).shape == (3, 32)
    dense = tiny.dense_features(images)
    assert dense.shape == (3, 20, 36, 32)
    np.testing.assert_allclose(np.linalg.norm(dense, axis=-1), 1, atol=1e-5)
    assert clip.dense_size(tiny.model, 64, 112) == (32, 56)


def test_dense_features_are_spatial(tiny):
    """Pixels far apart in an image of two halves differ; a constant image gives (almost) one feature."""
    image = np.zeros((1, 32, 64, 3), np.uint8)
    image[:, :, 32:] = (200, 30, 30)
    dense = tiny.dense_features(image)[0]
    assert float(dense[16, 4] @ dense[16, 60]) < float(dense[16, 4] @ dense[16, 8])


@pytest.mark.parametrize("images", [np.zeros((2, 8, 8, 3), np.float32), np.zeros((8, 8, 3), np.uint8),
                                    np.zeros((1, 8, 8, 4), np.uint8), np.zeros((0, 8, 8, 3), np.uint8), [[0]]])
def test_bad_images_raise(tiny, images):
    for fn in (tiny.encode_image, tiny.dense_features):
        with pytest.raises(clip.ClipInputError):
            fn(images)


@pytest.mark.parametrize("phrases", ["the mug", [], [1, 2], None])
def test_bad_phrases_raise(tiny, phrases):
    with pytest.raises(clip.ClipInputError):
        tiny.encode_text(phrases)


def test_hub_names_fail_fast_offline(monkeypatch, tmp_path):
    import huggingface_hub.constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path))  # an empty cache
    for spec in ("hf-hub:laion/CLIP-ViT-B-32-laion2B-s34B-b79K", "ViT-B-32:laion2b_s34b_b79k"):
        start = time.perf_counter()
        with pytest.raises(clip.ClipWeightsError, match="not in the local cache"):
            clip.load_clip(spec)
        assert time.perf_counter() - start < 5


@pytest.mark.parametrize("spec, message", [("no-such-model:tag", "unknown CLIP spec"), ("ViT-B-32", "names no weights"),
                                           ("ViT-B-32:no_such_tag", "unknown pretrained tag")])
def test_bad_specs_raise(spec, message):
    with pytest.raises(clip.ClipWeightsError, match=message):
        clip.load_clip(spec)


def test_missing_or_broken_folders_raise(tmp_path):
    with pytest.raises(clip.ClipWeightsError, match="no CLIP model folder"):
        clip.load_clip(tmp_path / "missing")
    with pytest.raises(clip.ClipWeightsError, match="is missing"):
        clip.load_clip(tmp_path)
    (tmp_path / clip.CONFIG_FILE).write_text("{not json")
    with pytest.raises(clip.ClipWeightsError, match="corrupted"):
        clip.load_clip(tmp_path)
    (tmp_path / clip.CONFIG_FILE).write_text(json.dumps({"model_cfg": TINY}))
    with pytest.raises(clip.ClipWeightsError, match="no weights"):
        clip.load_clip(tmp_path)
    (tmp_path / clip.WEIGHTS_FILE).write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{}")  # truncated safetensors
    with pytest.raises(clip.ClipWeightsError, match="could not load"):
        clip.load_clip(f"local-dir:{tmp_path}")


def test_export_then_load_clip_gives_identical_embeddings(tmp_path):
    import torch

    source = _tiny_model(seed=3)
    optimizer = torch.optim.AdamW(source.model.parameters())
    tc.save_checkpoint(tmp_path / "run" / "checkpoint", source.model, optimizer, {"model": TINY, "train": {}}, step=7)
    folder = tc.export_clip(tmp_path / "run", tmp_path / "exported", dtype="float32")
    images = np.random.default_rng(1).integers(0, 256, (2, 24, 40, 3), dtype=np.uint8)
    phrases = ["the shiny red mug", "a photo of a matte blue bowl."]
    for loaded in (clip.load_clip(folder), clip.load_clip(f"local-dir:{folder}"), clip.load_clip(str(folder))):
        np.testing.assert_array_equal(loaded.encode_text(phrases), source.encode_text(phrases))
        np.testing.assert_array_equal(loaded.dense_features(images), source.dense_features(images))
    half = clip.load_clip(tc.export_clip(tmp_path / "run", tmp_path / "half"))
    np.testing.assert_allclose(half.encode_image(images), source.encode_image(images), atol=2e-2)
    assert "step 7" in (tmp_path / "half" / "MODEL_CARD.md").read_text()


def test_captions_name_what_their_keys_say():
    rng = np.random.default_rng(0)
    for _ in range(200):
        labels = rng.integers(0, (6, 11, 3))
        text, key = clip_data.caption(labels, rng)
        assert clip_data.matches(np.array([key]), labels[None])[0, 0]
        assert key[1] == -1 or any(w in text for w in clip_data.COLOUR_WORDS[clip_data.COLOUR_NAMES[labels[1]]])
        assert " a a" not in f" {text}" and " a o" not in f" {text}"
    keys = np.array([[-1, 3, -1], [4, -1, 1]])
    assert clip_data.matches(keys, np.array([[4, 3, 1], [4, 2, 1], [0, 3, 0]])).tolist() == \
        [[True, True], [False, True], [True, False]]


def test_scene_samples_and_files(scenes, tmp_path):
    train, _ = scenes
    assert train["crops"].shape[1:] == (32, 32, 3) and len(train["crops"]) == len(train["crop_labels"]) > 5
    assert train["views"].shape[1:] == (48, 84, 3) and train["view_masks"].shape == train["views"].shape[:3]
    assert train["view_labels"].shape[1:] == (7, 3) and int(train["scenes"]) == 5
    path = clip_data.save_clip_data(tmp_path / "d.npz", train, clip_data.ClipDataConfig())
    assert np.array_equal(clip_data.load_clip_data(path)["crops"], train["crops"])
    with pytest.raises(clip_data.ClipDataError):
        clip_data.load_clip_data(tmp_path / "none.npz")


def test_short_cpu_training_lowers_the_loss_and_resumes(scenes, tmp_path):
    train, test = scenes
    config = tc.ClipTrainConfig(batch_size=32, view_batch=4, log_every=5, eval_every=10 ** 6, warmup_steps=5,
                                learning_rate=2e-3, eval_crops=64, eval_views=8, min_region_pixels=3)
    summary = tc.train_clip(tmp_path, 5.0, 30, config, TINY, data=train, eval_data=test, progress=False)
    assert summary["step"] == 30
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    losses = [r["crop_loss"] for r in rows if "crop_loss" in r]
    assert np.mean(losses[-3:]) < np.mean(losses[:2]) - 0.15  # chance: ln 32 = 3.47
    assert {"retrieval_top1", "attribute_acc", "region_top1"} <= set(summary["eval"])
    again = tc.train_clip(tmp_path, 5.0, 32, config, TINY, data=train, progress=False)
    assert (again["step"], again["steps_this_run"]) == (32, 2)
    with pytest.raises(tc.CheckpointError):
        tc.train_clip(tmp_path, 5.0, 50, config, clip.small_model_cfg(), data=train, progress=False)


def test_train_command_renders_trains_and_exports(tmp_path, capsys):
    from defcorn_agent import cli

    run = ["clip", "--workdir", str(tmp_path / "run"), "--data", str(tmp_path / "train.npz")]
    assert cli.train_main([*run, "--eval-data", str(tmp_path / "test.npz"), "--render", "4", "--model", "small",
                           "--steps", "2", "--batch-size", "8", "--view-batch", "2", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["step"] == 2
    assert (tmp_path / "train.npz").exists() and (tmp_path / "test.npz").exists()
    assert cli.train_main([*run, "--export", str(tmp_path / "exported")]) == 0
    assert clip.load_clip(tmp_path / "exported").encode_text(["a red mug"]).shape[0] == 1


def test_the_shipped_model_loads_offline():
    model = clip.load_clip()
    assert model.encode_text(["the red mug"]).shape == (1, model.embed_dim)


def test_value_path_equals_attention_when_all_tokens_agree():
    """With every token equal (constant image, zero positional embedding, class token = the patch token),
    attention returns the value of any token: the MaskCLIP tokens must then equal open_clip's image embedding."""
    import torch

    model = _tiny_model(seed=5).model
    x = torch.full((1, 3, 32, 32), 0.3)
    with torch.no_grad():
        model.visual.positional_embedding.zero_()
        model.visual.class_embedding.copy_(model.visual.conv1(x)[0, :, 0, 0])
        dense = clip.dense_tokens(model, x)
        pooled = model.encode_image(x)
    assert dense.shape == (1, 4, 4, 32)
    torch.testing.assert_close(dense.reshape(16, 32), pooled.expand(16, 32), rtol=1e-4, atol=1e-5)


def test_clip_loads_after_an_env_rendered_with_mesa():
    """Mesa's llvmpipe loads its libLLVM when an env renders; triton's LLVM beside it crashed the process
    when open_clip (torch -> triton) was imported afterwards. A fresh process renders first here."""
    import subprocess
    import sys

    script = ("import gymnasium as gym, defcorn_env\n"
              "env = gym.make('defcorn/PickPlace-v0', num_views=2, height=32, width=32, num_objects=1,"
              " scene_kind='table').unwrapped\n"
              "env.reset(seed=0)\n"
              "mesa = any('libLLVM' in line for line in open('/proc/self/maps'))\n"
              "from defcorn_agent.grounding import clip\n"
              "import torch\n"
              "print('mesa' if mesa else 'no-mesa', clip.load_clip().encode_text(['the can']).shape[0],"
              " torch.ones(2).sum().item())\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split()[1:] == ["1", "2.0"], done.stdout
