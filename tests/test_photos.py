"""Your own photos: an env scene written as PNG files + a calibration JSON, read back as a user would, gives
the perception's objects; sizes, the schema and missing files are checked with typed errors."""
import defcorn_env  # noqa: F401  (first: selects the offscreen GL backend)

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

from defcorn_agent.photos import (CALIBRATION_FILE, CalibrationError, MissingPhotoError, PhotoInputError,
                                  ViewCountError, default_support, load_photos, perceive_photos, read_calibration,
                                  save_observation)
from test_perception import _errors  # each true object's distance to the nearest kept slot, and the kept count

SEED = 1  # a TEST-split table scene of 4 objects, 3 views of 64 x 112 (the hull keeps 4 there; on seed 4, 8)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    env = gym.make("defcorn/PickPlace-v0", scene_kind="table", num_objects=4, num_views=3, height=64, width=112,
                   split="test").unwrapped
    obs, _ = env.reset(seed=SEED)
    centroids = env._built.world_centroids(env.data)
    env.close()
    folder = tmp_path_factory.mktemp("photos")
    return {"obs": obs, "centroids": centroids, "json": save_observation(obs, folder / "scene")}


@pytest.fixture(scope="module")
def perception():
    from defcorn_agent.oricorn.weights import load_weights
    from defcorn_agent.perception import Perception, PerceptionConfig

    params, config, _ = load_weights()
    return Perception(params, config, PerceptionConfig())


def test_the_written_folder_reads_back_as_the_observation(scene):
    obs, path = scene["obs"], scene["json"]
    assert path.name == CALIBRATION_FILE and sorted(p.name for p in path.parent.iterdir()) == [
        "calibration.json", "view_0.png", "view_1.png", "view_2.png"]
    written = json.loads(path.read_text())
    assert written["format"] == "defcorn-calibration" and written["version"] == 1
    assert set(written["views"][0]) == {"image", "width", "height", "fx", "fy", "cx", "cy", "camera_to_world"}
    assert len(written["boxes"]) == np.count_nonzero(np.any(obs["boxes"][:, 3:] > 0, axis=1))
    photos = load_photos(path)
    np.testing.assert_array_equal(photos.images, obs["images"])  # PNG is lossless
    np.testing.assert_allclose(photos.intrinsics, obs["intrinsics"], rtol=1e-6)
    np.testing.assert_allclose(photos.extrinsics, obs["extrinsics"], atol=1e-6)
    used = obs["boxes"][np.any(obs["boxes"][:, 3:] > 0, axis=1)]
    np.testing.assert_allclose(photos.boxes, used, atol=1e-6)
    assert photos.sizes == ((64, 112),) * 3


def test_perception_on_the_photos_recovers_the_objects(scene, perception):
    hyp = perceive_photos(scene["json"], perception=perception)
    errors, kept = _errors(hyp, scene["centroids"])
    assert hyp.source == "hull" and hyp.count == 1
    assert abs(kept - len(scene["centroids"])) <= 1, (kept, errors)
    assert np.sum(errors < 0.03) >= len(errors) - 1, errors
    # the same views given straight to the perception give the same objects
    obs = scene["obs"]
    direct = perception(obs["images"], obs["intrinsics"], obs["extrinsics"], obs["boxes"])
    np.testing.assert_allclose(np.asarray(hyp.states.c)[hyp.mask], np.asarray(direct.states.c)[direct.mask], atol=1e-4)


def test_photos_of_another_size_rescale_their_intrinsics(scene, tmp_path):
    obs, calib = scene["obs"], json.loads(scene["json"].read_text())
    images = []
    for k, image in enumerate(obs["images"]):  # 2x the calibrated size, as JPEG
        images.append(tmp_path / f"big_{k}.jpg")
        Image.fromarray(image).resize((224, 128), Image.BILINEAR).save(images[-1], quality=95)
    photos = load_photos(scene["json"], images=images)
    assert photos.images.shape == (3, 128, 224, 3) and photos.sizes == ((128, 224),) * 3
    np.testing.assert_allclose(photos.intrinsics, obs["intrinsics"] * 2, rtol=1e-6)
    small = load_photos(scene["json"], images=images, size=(64, 112))  # what the perception works at
    np.testing.assert_allclose(small.intrinsics, obs["intrinsics"], rtol=1e-5)
    assert np.abs(small.images.astype(int) - obs["images"]).mean() < 6
    # without width / height in the JSON the intrinsics are taken to be the image's own
    for view in calib["views"]:
        del view["width"], view["height"]
    np.testing.assert_allclose(load_photos(calib, images=images).intrinsics, obs["intrinsics"], rtol=1e-6)
    Image.fromarray(obs["images"][0]).resize((200, 128)).save(images[0])  # another aspect ratio: cropped?
    with pytest.raises(CalibrationError, match=r"big_0\.jpg is 200 x 128 pixels, calibrated at 112 x 64"):
        load_photos(scene["json"], images=images)


def test_missing_files_view_counts_and_bad_json_are_typed_errors(scene, tmp_path):
    folder = scene["json"].parent
    views = [folder / f"view_{k}.png" for k in range(3)]
    with pytest.raises(ViewCountError, match=r"2 images for the 3 views of .*calibration\.json"):
        load_photos(scene["json"], images=views[:2])
    with pytest.raises(MissingPhotoError, match=r"image file .*nowhere\.png does not exist"):
        load_photos(scene["json"], images=[views[0], views[1], tmp_path / "nowhere.png"])
    with pytest.raises(FileNotFoundError, match="calibration file"):  # MissingPhotoError is a FileNotFoundError
        read_calibration(tmp_path / "absent.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{'views': [")
    with pytest.raises(CalibrationError, match=r"bad\.json: not valid JSON"):
        read_calibration(bad)
    calib = json.loads(scene["json"].read_text())

    def broken(change):
        c = json.loads(json.dumps(calib))
        change(c)
        return c
    cases = [
        (lambda c: c["views"][1].pop("fx"), r"views\[1\]: missing fx"),
        (lambda c: c["views"][0].update(extrinsics=c["views"][0]["camera_to_world"]), r"unknown keys \['extrinsics'\]"),
        (lambda c: c["views"][0].update(camera_to_world=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), r"finite 4x4 array"),
        (lambda c: c["views"][0]["camera_to_world"][0].__setitem__(0, 2.0), r"views\[0\]: .*must be a rotation"),
        (lambda c: c["views"][2].update(fy=-1), r"views\[2\]\.fy must be a finite positive number"),
        (lambda c: c.update(views=[]), r"'views' must be a non-empty list"),
        (lambda c: c.update(version=2), r"version 2 is not supported"),
        (lambda c: c["boxes"][0].update(half_size=[0.1, 0.1]), r"boxes\[0\] must be a centre \(3\) and positive"),
    ]
    for change, message in cases:
        with pytest.raises(CalibrationError, match=message):
            read_calibration(broken(change))
    unnamed = broken(lambda c: c["views"][0].pop("image"))
    with pytest.raises(CalibrationError, match=r"views \[0\] name no image"):
        load_photos(unnamed)
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(PhotoInputError, match=r"text\.png: cannot read the image"):
        load_photos(scene["json"], images=[views[0], views[1], tmp_path / "text.png"])
    assert issubclass(CalibrationError, ValueError) and issubclass(ViewCountError, PhotoInputError)


def test_without_boxes_the_objects_stand_on_z_0(scene):
    obs = scene["obs"]
    table = obs["boxes"][0]
    top = table[2] + table[5]
    lowered = obs["extrinsics"].copy()
    lowered[:, 2, 3] -= top  # the same cameras in a world whose z = 0 is the table top
    support = default_support(obs["intrinsics"], lowered, (64, 112))
    assert support.shape == (1, 6) and abs(support[0, 2] + support[0, 5]) < 1e-6  # top face at z = 0
    lo, hi = support[0, :2] - support[0, 3:5], support[0, :2] + support[0, 3:5]
    xy = scene["centroids"][:, :2]
    assert np.all((xy > lo) & (xy < hi)), (lo, hi, xy)  # every object stands on it
    assert np.all(support[0, 3:5] >= 0.1)


def test_the_module_imports_no_training_or_evaluation_code():
    code = ("import sys, defcorn_agent.photos; print(' '.join(m for m in sys.modules if m.startswith('defcorn')))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert "defcorn_agent.photos" in loaded
    assert not [m for m in loaded if any(w in m for w in ("train", "evaluate", "pretrain", "_eval", "demo", "cli"))]
