"""FlowDec model folders: save -> load identity, refusal of missing/truncated/mismatched files."""

import json

import numpy as np
import pytest
import torch

from flowdec.actions import AtomicAction as A
from flowdec.centroids import ActionCentroids
from flowdec.checkpoint import (
    flatten_optimizer_state,
    load_tensors,
    save_tensors,
    unflatten_optimizer_state,
)
from flowdec.codec import CodecConfig, LatentCodec
from flowdec.decorruptor import DECORRUPTORS
from flowdec.errors import CheckpointError
from flowdec.filter import FlowDec, FlowDecConfig
from flowdec.velocity import VelocityNet, VelocityNetConfig


def build() -> FlowDec:
    codec = LatentCodec.from_config(
        CodecConfig(
            frame_size=16,
            block_out_channels=(8, 16),
            latent_channels=4,
            norm_num_groups=8,
            scaling_factor=4.0,
        ),
        seed=0,
    )
    net = VelocityNet(
        VelocityNetConfig(
            latent_channels=4, block_out_channels=(8, 16), norm_num_groups=8, attention=False
        ),
        seed=1,
    )
    cents = ActionCentroids()
    cents.update(A.FORWARD_25, np.random.default_rng(0).normal(size=(5, 4, 8, 8)))
    return FlowDec(codec, net, cents, FlowDecConfig(steps=2, w_theta=0.0, seed=3))


def run(fd, frames):
    fd.reset(seed=3)
    return [fd.decorrupt(frames[0]), fd.decorrupt(frames[1], A.FORWARD_25)]


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    folder = tmp_path_factory.mktemp("model")
    fd = build()
    fd.save_pretrained(folder)
    frames = np.random.default_rng(1).integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    return folder, fd, frames


def copy_folder(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_save_load_gives_identical_outputs(saved):
    folder, fd, frames = saved
    back = FlowDec.from_pretrained(folder)
    for a, b in zip(run(fd, frames), run(back, frames), strict=True):
        np.testing.assert_array_equal(a, b)
    assert back.last_stats.c3_ran
    assert back.config == fd.config
    names = sorted(p.name for p in folder.rglob("*") if p.is_file())
    assert all(n.endswith((".json", ".safetensors")) for n in names), names  # no pickle


def test_overrides_and_registry_factories(saved):
    folder, _, _ = saved
    fast = FlowDec.from_pretrained(folder, steps=5)
    assert fast.config.steps == 5
    full = DECORRUPTORS.get("flowdec")(folder)
    c1 = DECORRUPTORS.get("flowdec-c1")(folder)
    assert full.config.temporal_filter and not c1.config.temporal_filter


@pytest.mark.parametrize(
    "name", ["velocity.safetensors", "centroids.safetensors", "codec/codec.safetensors"]
)
def test_truncated_or_missing_tensor_files_are_refused(saved, tmp_path, name):
    folder = copy_folder(saved[0], tmp_path / "m")
    path = folder / name
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match=path.name):
        FlowDec.from_pretrained(folder)
    path.write_bytes(b"\xff" * 64)  # garbage header
    with pytest.raises(CheckpointError, match=path.name):
        FlowDec.from_pretrained(folder)
    path.unlink()
    with pytest.raises(CheckpointError, match=path.name):
        FlowDec.from_pretrained(folder)


def test_mismatched_config_and_version_are_refused(saved, tmp_path):
    folder = copy_folder(saved[0], tmp_path / "m")
    cfg_path = folder / "flowdec_config.json"
    meta = json.loads(cfg_path.read_text())
    bad = json.loads(json.dumps(meta))
    bad["velocity"]["block_out_channels"] = [16, 32]  # shapes no longer match the weights
    cfg_path.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="velocity.safetensors"):
        FlowDec.from_pretrained(folder)
    bad = dict(meta, format_version=99)
    cfg_path.write_text(json.dumps(bad))
    with pytest.raises(CheckpointError, match="format_version"):
        FlowDec.from_pretrained(folder)
    cfg_path.write_text("{not json")
    with pytest.raises(CheckpointError, match="flowdec_config.json"):
        FlowDec.from_pretrained(folder)
    cfg_path.unlink()
    with pytest.raises(CheckpointError, match="flowdec_config.json"):
        FlowDec.from_pretrained(folder)
    with pytest.raises(CheckpointError):
        FlowDec.from_pretrained(tmp_path / "nowhere")


def test_tensor_files_check_names_and_shapes(tmp_path):
    path = tmp_path / "t.safetensors"
    save_tensors(path, {"a": torch.zeros(2, 3)})
    assert load_tensors(path, {"a": (2, 3)})["a"].shape == (2, 3)
    with pytest.raises(CheckpointError, match="shape"):
        load_tensors(path, {"a": (3, 2)})
    with pytest.raises(CheckpointError, match="missing"):
        load_tensors(path, {"a": (2, 3), "b": (1,)})


def test_optimizer_state_round_trips_without_pickle(tmp_path):
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    net(torch.randn(4, 3)).sum().backward()
    opt.step()
    tensors, skeleton = flatten_optimizer_state(opt.state_dict())
    save_tensors(tmp_path / "o.safetensors", tensors)
    restored = unflatten_optimizer_state(
        load_tensors(tmp_path / "o.safetensors"), json.loads(json.dumps(skeleton))
    )
    opt2 = torch.optim.AdamW(torch.nn.Linear(3, 2).parameters(), lr=1e-3)
    opt2.load_state_dict(restored)
    for k, v in opt.state_dict()["state"][0].items():
        assert torch.equal(torch.as_tensor(v), torch.as_tensor(opt2.state_dict()["state"][0][k]))
