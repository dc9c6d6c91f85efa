"""Checkpoints: round trip, clear errors on missing, corrupted or mismatched files."""
import json

import jax.numpy as jnp
import numpy as np
import pytest

from defcorn_agent.checkpoint import CheckpointError, load_meta, restore, restore_params, save

TREE = {"dense": {"kernel": jnp.arange(6.0).reshape(2, 3), "bias": jnp.ones(3)}, "step": jnp.array(7)}


def test_round_trip_keeps_arrays_config_and_step(tmp_path):
    save(tmp_path / "ck", TREE, {"width": 3, "sizes": [1, 2]}, step=7, metrics={"acc": 0.5})
    restored, meta = restore(tmp_path / "ck", TREE)
    np.testing.assert_array_equal(restored["dense"]["kernel"], TREE["dense"]["kernel"])
    assert meta["config"] == {"width": 3, "sizes": [1, 2]} and meta["step"] == 7 and meta["metrics"]["acc"] == 0.5
    assert not list((tmp_path / "ck").glob(".*.tmp"))


def test_restore_params_only_traces_the_template(tmp_path):
    save(tmp_path / "ck", TREE, {}, step=1)
    calls = []

    def make_template():  # run under jax.eval_shape: traced once, never executed on arrays
        calls.append(1)
        return {"dense": {"kernel": jnp.zeros((2, 3)), "bias": jnp.zeros(3)}, "step": jnp.array(0)}

    restored, meta = restore_params(tmp_path / "ck", make_template)
    assert len(calls) == 1 and meta["step"] == 1
    np.testing.assert_array_equal(restored["dense"]["kernel"], TREE["dense"]["kernel"])
    assert isinstance(restored["dense"]["bias"], type(jnp.ones(1)))
    with pytest.raises(CheckpointError):
        restore_params(tmp_path / "ck", lambda: {"dense": {"kernel": jnp.zeros((3, 3)), "bias": jnp.zeros(3)},
                                                 "step": jnp.array(0)})


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        restore(tmp_path / "nothing", TREE)


def test_corrupted_bytes_fail_the_hash(tmp_path):
    folder = save(tmp_path / "ck", TREE, {}, step=0)
    data = bytearray((folder / "state.msgpack").read_bytes())
    data[-1] ^= 0xFF
    (folder / "state.msgpack").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupted"):
        restore(folder, TREE)
    (folder / "meta.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="corrupted checkpoint metadata"):
        load_meta(folder)


def test_other_model_shape_is_rejected(tmp_path):
    folder = save(tmp_path / "ck", TREE, {}, step=0)
    other = {"dense": {"kernel": jnp.zeros((3, 3)), "bias": jnp.ones(3)}, "step": jnp.array(0)}
    with pytest.raises(CheckpointError, match="does not fit"):
        restore(folder, other)
    assert json.loads((folder / "meta.json").read_text())["step"] == 0
