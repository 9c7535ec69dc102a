"""Resumable trainer state: optimizer, RNGs and extras round-trip; bad state is refused."""

import json

import numpy as np
import pytest
import torch

from flowdec.errors import CheckpointError
from flowdec.training.trainer_state import (
    STATE_JSON,
    STATE_TENSORS,
    load_training_state,
    save_training_state,
)


def stepped_optimizer() -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2, betas=(0.8, 0.95))
    for _ in range(3):
        opt.zero_grad()
        net(torch.randn(4, 3)).pow(2).mean().backward()
        opt.step()
    return net, opt


def test_round_trip_restores_optimizer_rngs_and_extra(tmp_path):
    net, opt = stepped_optimizer()
    rng, gen = np.random.default_rng(5), torch.Generator().manual_seed(7)
    rng.random(3), torch.rand(2, generator=gen)
    save_training_state(tmp_path, opt, {"step": 3}, np_rng=rng, torch_gen=gen)
    want_np, want_t = rng.random(), torch.rand(1, generator=gen)

    fresh = torch.optim.AdamW(net.parameters(), lr=1.0)
    rng2, gen2 = np.random.default_rng(0), torch.Generator().manual_seed(0)
    assert load_training_state(tmp_path, fresh, np_rng=rng2, torch_gen=gen2) == {"step": 3}
    a, b = opt.state_dict(), fresh.state_dict()
    assert a["param_groups"] == b["param_groups"] and b["param_groups"][0]["betas"] == (0.8, 0.95)
    for idx, entry in a["state"].items():
        for key, value in entry.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(b["state"][idx][key]))
    assert rng2.random() == want_np and torch.equal(torch.rand(1, generator=gen2), want_t)


def test_an_older_format_and_a_truncated_file_are_refused(tmp_path):
    _, opt = stepped_optimizer()
    save_training_state(tmp_path, opt, {})
    meta = json.loads((tmp_path / STATE_JSON).read_text())
    (tmp_path / STATE_JSON).write_text(json.dumps({**meta, "format": "flowdec-trainer-state"}))
    with pytest.raises(CheckpointError, match="format"):
        load_training_state(tmp_path, opt)
    (tmp_path / STATE_JSON).write_text(json.dumps(meta))
    data = (tmp_path / STATE_TENSORS).read_bytes()
    (tmp_path / STATE_TENSORS).write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_training_state(tmp_path, opt)


def test_a_state_for_another_model_is_refused(tmp_path):
    _, opt = stepped_optimizer()
    save_training_state(tmp_path, opt, {})
    other = torch.optim.AdamW(torch.nn.Linear(5, 5).parameters())
    with pytest.raises(CheckpointError, match="does not fit"):
        load_training_state(tmp_path, other)
