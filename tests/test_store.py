"""Dataset storage: atomic shards, manifest, resume, and clear errors on bad files."""

import json

import numpy as np
import pytest

from learning import schema, store

CONFIG = {"gait": "trot", "seed": 0}


def fake(k, t=5, first_id=0, seed=0):
    rng = np.random.default_rng(seed)
    out = {f: rng.normal(size=(k, t, *sh)).astype(np.float32)
           for f, sh in schema.STEP_FIELDS.items()}
    out["rollout_id"] = np.arange(first_id, first_id + k, dtype=np.int64)
    out["t0"] = np.zeros(k, np.float32)
    return out


def test_round_trip_counts_and_resume(tmp_path):
    w = store.ShardWriter(tmp_path, CONFIG, {"jax": "x"})
    a, b = fake(3), fake(2, first_id=10, seed=1)
    w.write(0, a, dropped=1)
    # an interrupted run: reopen, shard 0 is kept, shard 1 still to do
    w = store.ShardWriter(tmp_path, CONFIG, {"jax": "x"})
    assert w.done == {0}
    with pytest.raises(ValueError, match="already"):
        w.write(0, a, dropped=1)
    w.write(1, b, dropped=0)
    man = w.finish(wall_s=1.0)
    assert man["totals"] == dict(shards=2, samples=25, kept_rollouts=5, dropped_rollouts=1)
    d = store.load(tmp_path)
    np.testing.assert_array_equal(d["state"], np.concatenate([a["state"], b["state"]]))
    np.testing.assert_array_equal(d["rollout_id"], [0, 1, 2, 10, 11])
    assert not list(tmp_path.glob("*.tmp"))


def test_another_configuration_is_refused(tmp_path):
    store.ShardWriter(tmp_path, CONFIG, {}).write(0, fake(1), 0)
    with pytest.raises(ValueError, match="another configuration.*seed"):
        store.ShardWriter(tmp_path, {**CONFIG, "seed": 1}, {})
    w = store.ShardWriter(tmp_path, {**CONFIG, "seed": 1}, {}, overwrite=True)
    assert w.done == set() and not list(tmp_path.glob("shard_*"))


def test_another_expert_is_refused_and_legacy_manifests_resume(tmp_path):
    expert = {"gait": {"name": "jump", "kp": 2.5, "kd": 0.25}, "delay_ms": 0}
    store.ShardWriter(tmp_path / "a", CONFIG, {}, expert=expert).write(0, fake(1), 0)
    assert store.read_manifest(tmp_path / "a")["expert"] == expert
    assert store.ShardWriter(tmp_path / "a", CONFIG, {}, expert=expert).done == {0}
    other = {**expert, "gait": {**expert["gait"], "kd": 0.08}}
    with pytest.raises(ValueError, match=r"other parameters \(gait.kd: 0.25 there, 0.08 now"):
        store.ShardWriter(tmp_path / "a", CONFIG, {}, expert=other)
    # a manifest from before the expert's parameters were recorded resumes as it did
    store.ShardWriter(tmp_path / "b", CONFIG, {}).write(0, fake(1), 0)
    assert store.ShardWriter(tmp_path / "b", CONFIG, {}, expert=expert).done == {0}


def test_a_dataset_of_the_old_state_layout_asks_for_a_recollection(tmp_path):
    store.ShardWriter(tmp_path, CONFIG, {}).write(0, fake(1), 0)
    man = json.loads((tmp_path / store.MANIFEST).read_text())
    (tmp_path / store.MANIFEST).write_text(json.dumps({**man, "version": 1}))
    with pytest.raises(ValueError, match="version 1 stored the state with the base yaw"):
        store.load(tmp_path)


def test_corrupt_partial_and_missing_files_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a dataset directory"):
        store.load(tmp_path)
    w = store.ShardWriter(tmp_path, CONFIG, {})
    w.write(0, fake(2), 0)
    with pytest.raises(ValueError, match="did not finish"):
        store.load(tmp_path)
    assert store.load(tmp_path, allow_partial=True)["state"].shape == (2, 5, 43)
    w.finish()
    shard = tmp_path / store.shard_name(0)
    raw = shard.read_bytes()
    shard.write_bytes(raw[: len(raw) // 2])  # truncated
    with pytest.raises(ValueError, match="checksum mismatch"):
        store.load(tmp_path)
    with pytest.raises(ValueError, match="checksum mismatch"):  # resuming checks too
        store.ShardWriter(tmp_path, CONFIG, {})
    shard.unlink()
    with pytest.raises(ValueError, match="missing"):
        store.load(tmp_path)
    (tmp_path / store.MANIFEST).write_text("{ not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        store.load(tmp_path)


def test_a_shard_that_breaks_the_schema_is_named(tmp_path):
    w = store.ShardWriter(tmp_path, CONFIG, {})
    bad = fake(2)
    bad["meas"] = bad["meas"][..., :29]
    with pytest.raises(ValueError, match=r"shard 0: field 'meas' has shape \(2, 5, 29\)"):
        w.write(0, bad, 0)
    bad["meas"] = fake(2)["meas"][..., :30]  # a dataset of the paper's 30 channels
    with pytest.raises(ValueError, match="before the IMU attitude channels"):
        w.write(0, bad, 0)
    bad = fake(2)
    bad["tau"][0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="'tau' has non-finite"):
        w.write(0, bad, 0)
    del bad["tau"]
    with pytest.raises(ValueError, match=r"missing fields \['tau'\]"):
        w.write(0, bad, 0)
    man = json.loads((tmp_path / store.MANIFEST).read_text())
    assert man["shards"] == []  # nothing half-written was recorded
