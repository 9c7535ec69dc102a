"""flowdec collect: shards read back as identical pairs; deterministic; CLI wiring."""

import json
import os

import numpy as np
import pytest

from evaluation.collect import CollectConfig, collect, iter_pairs, read_manifest, read_shard
from flowdec.actions import AtomicAction
from flowdec.cli import build_parser
from flowdec.data import FramePair
from flowdec.errors import ConfigError


def _config(out, **kw):
    base = dict(
        split="val_unseen",
        out=str(out),
        pairs=45,
        frame_size=32,
        seed=3,
        shard_size=20,
        noise=0.3,
        max_episode_steps=30,
    )
    base.update(kw)
    return CollectConfig(**base)


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    out = tmp_path_factory.mktemp("pairs")
    manifest = collect(_config(out), progress=False)
    return out, manifest


def test_manifest_and_shards(collection):
    out, manifest = collection
    assert manifest == read_manifest(out)
    assert manifest["pairs"] == 45 and len(manifest["shards"]) == 3
    assert sum(manifest["counts"].values()) == 45
    assert manifest["split"] == "val_unseen" and manifest["frame_size"] == 32
    assert manifest["seed"] == 3 and manifest["scenes"]
    assert all(s.startswith("house-100") for s in manifest["scenes"])
    assert {"FORWARD_25"} <= set(manifest["counts"])
    assert json.load(open(os.path.join(out, "manifest.json")))["format"] == "flowdec-pairs-v1"


def test_shards_read_back_identical_pairs(collection):
    out, manifest = collection
    stored = []
    for s in manifest["shards"]:
        data = read_shard(os.path.join(out, s["file"]))
        assert data["frames"].dtype == np.uint8 and data["frames"].shape[1:] == (32, 32, 3)
        for a, c, p in zip(data["actions"], data["current"], data["previous"], strict=True):
            stored.append((int(a), data["frames"][c], data["frames"][p]))
    pairs = list(iter_pairs(out))
    assert len(pairs) == len(stored) == 45
    for pair, (a, cur, prev) in zip(pairs, stored, strict=True):
        assert isinstance(pair, FramePair)
        assert pair.action.embedding_id == a
        assert np.array_equal(pair.current, cur) and np.array_equal(pair.previous, prev)
    # consecutive pairs of one trajectory chain: this pair's previous is the last one's current
    data = read_shard(os.path.join(out, manifest["shards"][0]["file"]))
    same_traj = data["episode"][1:] == data["episode"][:-1]
    assert np.array_equal(data["previous"][1:][same_traj], data["current"][:-1][same_traj])
    # a STOP pair shows the same frame twice; a moving pair does not
    for pair in pairs:
        if pair.action is AtomicAction.STOP:
            assert np.array_equal(pair.current, pair.previous)


def test_seeded_stream_is_a_shuffle(collection):
    out, _ = collection
    plain = list(iter_pairs(out))
    shuffled = list(iter_pairs(out, seed=1))
    again = list(iter_pairs(out, seed=1))
    key = [(p.action.embedding_id, p.current.tobytes()) for p in plain]
    key_s = [(p.action.embedding_id, p.current.tobytes()) for p in shuffled]
    assert key != key_s and sorted(key) == sorted(key_s)
    assert key_s == [(p.action.embedding_id, p.current.tobytes()) for p in again]


def test_same_seed_same_files_and_refuses_to_overwrite(collection, tmp_path):
    out, manifest = collection
    manifest2 = collect(_config(tmp_path, pairs=20), progress=False)
    a = read_shard(os.path.join(out, manifest["shards"][0]["file"]))
    b = read_shard(os.path.join(tmp_path, manifest2["shards"][0]["file"]))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    with pytest.raises(ConfigError, match="already holds"):
        collect(_config(tmp_path, pairs=20), progress=False)


def test_cli_arguments_and_bad_config(tmp_path):
    args = build_parser("collect").parse_args(
        [
            "collect",
            "--split",
            "train",
            "--out",
            str(tmp_path),
            "--pairs",
            "10",
            "--frame-size",
            "64",
            "--seed",
            "5",
            "--workers",
            "2",
        ]
    )
    assert (args.split, args.pairs, args.frame_size, args.seed, args.workers) == (
        "train",
        10,
        64,
        5,
        2,
    )
    with pytest.raises(ConfigError, match="unknown split"):
        _config(tmp_path, split="test")
    with pytest.raises(ConfigError):
        _config(tmp_path, turn_units=(45,))
    with pytest.raises(ConfigError, match="no manifest"):
        list(iter_pairs(tmp_path))
