"""`defcorn-datagen`: a killed generator resumes without losing or duplicating shards; reports."""
import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from defcorn_env.datagen import cli
from defcorn_env.datagen.scenes import default_scene_config, generate_scene_shard
from defcorn_env.datagen.storage import DatasetError, load_manifest, missing_shards, read_shard, shard_path

REPO = Path(__file__).resolve().parents[1]
SCENE_ARGS = ["scenes", "--shards", "3", "--shard-size", "2", "--seed", "5", "--image-size", "32x48", "--no-progress"]


def test_killed_scene_generator_resumes_to_the_uninterrupted_result(tmp_path):
    out = tmp_path / "scenes"
    proc = subprocess.Popen([sys.executable, "-m", "defcorn_env.datagen.cli", *SCENE_ARGS, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not shard_path(out, 0).exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    manifest = load_manifest(out)
    left = missing_shards(out, manifest)
    assert 0 not in left and left, "the kill should land after the first shard and before the last"

    assert cli.main([*SCENE_ARGS, "--out", str(out)]) == 0
    assert missing_shards(out, manifest) == [] and not list(out.glob(".*.tmp"))
    config = dataclasses.replace(default_scene_config(), image_size=(32, 48))
    for i in range(3):
        expected = generate_scene_shard(config, 5, i, 2)
        got = read_shard(shard_path(out, i))
        assert set(got) == set(expected)
        for key in expected:
            np.testing.assert_array_equal(got[key], expected[key], err_msg=f"shard {i} key {key}")


def test_ranks_share_a_folder_with_disjoint_shards_equal_to_one_rank(tmp_path):
    args = ["scenes", "--shards", "3", "--shard-size", "1", "--seed", "5", "--image-size", "32x48", "--no-progress"]
    shared, single = tmp_path / "ranks", tmp_path / "single"
    procs = [subprocess.Popen([sys.executable, "-m", "defcorn_env.datagen.cli", *args, "--out", str(shared),
                               "--rank", str(rank), "--world-size", "2"], cwd=REPO, stdout=subprocess.PIPE)
             for rank in (0, 1)]
    runs = [json.loads(proc.communicate(timeout=300)[0]) for proc in procs]
    assert [proc.returncode for proc in procs] == [0, 0]
    assert [run["this_run"]["shards_written"] for run in runs] == [[0, 2], [1]]  # concurrently, one folder
    assert cli.main([*args, "--out", str(single)]) == 0
    assert load_manifest(shared) == load_manifest(single)
    for i in range(3):
        got, expected = read_shard(shard_path(shared, i)), read_shard(shard_path(single, i))
        assert set(got) == set(expected)
        for key in expected:
            np.testing.assert_array_equal(got[key], expected[key], err_msg=f"shard {i} key {key}")
    assert cli.main([*args, "--out", str(shared), "--rank", "1", "--world-size", "2"]) == 0  # resumes: nothing left
    with pytest.raises(SystemExit):
        cli.main([*args, "--out", str(shared), "--rank", "2", "--world-size", "2"])


def test_pairs_cli_writes_a_dataset_and_reports_its_balance(tmp_path, capsys):
    out = tmp_path / "pairs"
    args = ["pairs", "--out", str(out), "--shards", "2", "--shard-size", "8", "--batch-size", "8",
            "--shapes-per-category", "1", "--no-progress"]
    assert cli.main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["items"] == 16 and summary["this_run"]["written"] == 2
    assert 0.0 < summary["balance"]["occupancy"] < 1.0 and summary["balance"]["near_contact_fraction"] == 0.5
    assert cli.main(args) == 0 and json.loads(capsys.readouterr().out)["this_run"]["written"] == 0
    with pytest.raises(SystemExit):
        cli.main(["pairs", "--out", str(out), "--shards", "2", "--shard-size", "6", "--batch-size", "4"])


def test_resuming_with_other_settings_is_refused(tmp_path, capsys):
    args = ["scenes", "--out", str(tmp_path / "scenes"), "--shards", "1", "--shard-size", "1", "--image-size",
            "32x48", "--no-progress"]
    assert cli.main(args) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:  # the DatasetError, as one line and exit status 2
        cli.main([*args, "--seed", "9"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.startswith("defcorn-datagen scenes: error: ") and "another dataset" in err
    assert len(err.splitlines()) == 1
    manifest = dataclasses.replace(load_manifest(tmp_path / "scenes"), seed=9)
    with pytest.raises(DatasetError, match="another dataset"):  # the library call still raises the typed error
        cli.generate_shards(tmp_path / "scenes", manifest, lambda i: {}, progress=False)


@pytest.mark.parametrize("argv, message", [
    (["scenes", "--out", "x", "--shards", "1", "--image-size", "64by112"], "image size must look like 64x112"),
    (["pairs", "--out", "x", "--shards", "0"], "argument --shards: must be >= 1, got 0"),
    (["pairs", "--out", "x", "--shards", "two"], "argument --shards: expected an integer, got 'two'"),
    (["scenes", "--out", "x", "--shards", "1", "--seed", "-1"], "argument --seed: must be >= 0, got -1"),
    (["scenes", "--out", "x", "--shards", "1", "--minutes", "-2"], "argument --minutes: must be a finite number >= 0"),
    (["scenes", "--out", "x", "--shards", "1", "--rank", "2", "--world-size", "2"], "--rank must lie in 0..1"),
    (["pairs", "--out", "x", "--shards", "1", "--shard-size", "6", "--batch-size", "4"], "must be a multiple of"),
    (["clouds", "--out", "x"], "invalid choice: 'clouds'"),
])
def test_bad_arguments_are_clear_errors(argv, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_:
        cli.main([str(tmp_path / a) if a == "x" else a for a in argv])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "Traceback" not in err
    assert [line for line in err.splitlines() if "error:" in line] == [err.splitlines()[-1]] and message in err
    assert not (tmp_path / "x").exists()  # refused before anything is written
