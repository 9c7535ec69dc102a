"""The ONNX Runtime backend: same answers as eager torch, checked and cached exports, typed errors.

Needs the ``onnx`` extra's packages (``[dev]`` installs them, so ``make test`` runs these); the
tests that only check configs and the missing-package error run without them.
"""

import json
import sys

import numpy as np
import pytest
import torch
from torch import nn

from flowdec.actions import AtomicAction as A
from flowdec.backends import (
    BACKENDS,
    BackendConfigError,
    BackendUnavailableError,
    ExportMismatchError,
    check_backend,
    inference_calls,
)
from flowdec.baselines.dpm import DecDPM, DPMConfig, DPMModel
from flowdec.centroids import ActionCentroids
from flowdec.codec import CodecConfig, LatentCodec, frames_to_tensor
from flowdec.errors import ConfigError, FlowDecError, FrameError
from flowdec.filter import FlowDec, FlowDecConfig
from flowdec.velocity import VelocityNet, VelocityNetConfig

C = 4
NET = VelocityNetConfig(
    latent_channels=C, block_out_channels=(8, 16), norm_num_groups=8, attention=True,
    attention_head_dim=8, prediction="x1_residual",
)  # fmt: skip
needs_ort = pytest.mark.usefixtures("onnx_cache")


def tiny_codec() -> LatentCodec:
    cfg = CodecConfig(
        frame_size=16, block_out_channels=(8, 16), latent_channels=C, norm_num_groups=8,
        scaling_factor=4.0, shift=0.1,
    )  # fmt: skip
    return LatentCodec.from_config(cfg, seed=0).eval()


def frames(n: int, seed: int = 0, side: int = 16) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, side, side, 3), dtype=np.uint8)


def centroids(shape=(C, 8, 8)) -> ActionCentroids:
    c = ActionCentroids()
    rng = np.random.default_rng(0)
    for a in A:
        c.update(a, rng.normal(size=(4, *shape)))
    return c


@pytest.fixture(scope="module")
def onnx_cache(tmp_path_factory):
    """One cache for the module (exports are shared), pointed to by $FLOWDEC_ONNX_CACHE."""
    pytest.importorskip("onnxruntime", reason="the onnx extra is not installed")
    folder = tmp_path_factory.mktemp("onnx-cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("FLOWDEC_ONNX_CACHE", str(folder))
    yield folder
    mp.undo()


def max_level_diff(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.abs(a.astype(np.int16) - b.astype(np.int16)).max())


# ---- configs and errors (no onnxruntime needed) ------------------------------------------------


def test_unknown_backends_are_config_errors_that_list_the_known_ones():
    assert check_backend("onnxruntime") == "onnxruntime"
    with pytest.raises(ConfigError, match="known: \\['torch', 'onnxruntime'\\]"):
        check_backend("tensorrt")
    with pytest.raises(ConfigError, match="unknown backend"):
        FlowDecConfig(backend="openvino")
    with pytest.raises(ConfigError, match="frozen_graphs"):
        FlowDecConfig(backend="onnxruntime", frozen_graphs=True)
    with pytest.raises(ConfigError, match="decoder must be one of"):
        FlowDecConfig(decoder="tiny")
    with pytest.raises(ConfigError, match="unknown backend"):
        DecDPM(DPMModel(DPMConfig(unet=VelocityNetConfig(**{**NET.to_dict(),
               "prediction": "velocity"}))), tiny_codec(), backend="tvm")  # fmt: skip
    assert BACKENDS == ("torch", "onnxruntime")


def test_onnxruntime_is_cpu_float32_and_velocity_net_only():
    codec, net = tiny_codec(), VelocityNet(NET, seed=0).eval()
    with pytest.raises(BackendConfigError, match="CPU in float32"):
        inference_calls("onnxruntime", net, codec, "cpu", torch.bfloat16)
    with pytest.raises(BackendConfigError, match="exports a VelocityNet"):
        inference_calls("onnxruntime", lambda *a: a[0], codec)


def test_a_missing_onnxruntime_is_a_typed_import_error_with_the_install_hint(monkeypatch):
    from flowdec.backends.onnx_export import require_exporter

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import raises ImportError
    codec, net = tiny_codec(), VelocityNet(NET, seed=0).eval()
    with pytest.raises(BackendUnavailableError, match=r"pip install 'flowdec-vln\[onnx\]'") as err:
        FlowDec(codec, net, None, FlowDecConfig(temporal_filter=False, backend="onnxruntime"))
    assert isinstance(err.value, ImportError) and isinstance(err.value, FlowDecError)
    with pytest.raises(BackendUnavailableError, match="onnxruntime"):
        require_exporter("torchscript")


# ---- numerics against eager ----------------------------------------------------------------


@needs_ort
def test_velocity_and_codec_match_eager_at_every_batch_with_one_export_per_shape():
    from flowdec.backends.onnx_runtime import OrtCodec, OrtVelocity

    g = torch.Generator().manual_seed(0)
    net, codec = VelocityNet(NET, seed=0).eval(), tiny_codec()
    ort_v, ort_c = OrtVelocity(net), OrtCodec(codec)
    for b in (1, 3, 2):
        z_t, z_cur, diff = (torch.randn(b, C, 8, 8, generator=g) for _ in range(3))
        t, ids = torch.rand(b, generator=g), torch.randint(0, NET.num_action_ids, (b,), generator=g)
        x = frames_to_tensor(frames(b, seed=b))
        with torch.no_grad():
            torch.testing.assert_close(
                ort_v(z_t, t, z_cur, diff, ids), net(z_t, t, z_cur, diff, ids), rtol=1e-4, atol=1e-4
            )
            torch.testing.assert_close(
                ort_v(z_t, 0.3, z_cur, None, ids),
                net(z_t, 0.3, z_cur, None, ids),
                rtol=1e-4,
                atol=1e-4,
            )
            torch.testing.assert_close(ort_c.encode(x), codec.encode(x), rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(ort_c.decode(z_t), codec.decode(z_t), rtol=1e-4, atol=1e-4)
        # fmt: skip
    assert len(ort_v.graph) == len(ort_c.encoder) == len(ort_c.decoder) == 1  # dynamic batch
    z = torch.randn(1, C, 12, 12, generator=g)
    with torch.no_grad():
        ort_v(z, 0.5, z + 1, None, torch.zeros(1).long())
    assert len(ort_v.graph) == 2  # a new latent size is a new export


@needs_ort
def test_inputs_are_checked_as_the_eager_networks_check_them():
    from flowdec.backends.onnx_runtime import OrtCodec, OrtVelocity

    ort_v, ort_c = OrtVelocity(VelocityNet(NET, seed=0).eval()), OrtCodec(tiny_codec())
    z = torch.zeros(1, C, 8, 8)
    with pytest.raises(ConfigError, match="action ids"):
        ort_v(z, 0.5, z, None, torch.tensor([99]))
    with pytest.raises(FrameError, match="multiple of 2"):
        ort_c.encode(torch.zeros(1, 3, 15, 16))
    with pytest.raises(FrameError, match="latents of shape"):
        ort_c.decode(torch.zeros(1, C + 1, 8, 8))


@needs_ort
def test_flowdec_on_onnxruntime_gives_eager_frames_and_decisions():
    codec, net = tiny_codec(), VelocityNet(NET, seed=0).eval()
    seq = frames(4, seed=3)
    outs, stats = {}, {}
    for backend in ("torch", "onnxruntime"):
        cfg = FlowDecConfig(steps=3, w_theta=0.0, seed=5, backend=backend)
        fd = FlowDec(codec, net, centroids(), cfg)
        outs[backend] = [fd.decorrupt(seq[0])] + [fd.decorrupt(f, A.FORWARD_25) for f in seq[1:]]
        stats[backend] = [(s.c3_ran, s.fused) for s in list(fd.history)]
    for a, b in zip(outs["torch"], outs["onnxruntime"], strict=True):
        assert max_level_diff(a, b) <= 1
    assert stats["torch"] == stats["onnxruntime"] and stats["torch"][1][0]  # c3 ran alike


@needs_ort
def test_a_frames_result_does_not_depend_on_its_batch():
    codec, net = tiny_codec(), VelocityNet(NET, seed=0).eval()
    cfg = FlowDecConfig(steps=2, temporal_filter=False, backend="onnxruntime")
    fd = FlowDec(codec, net, None, cfg)  # noise per frame (seed, episode index): any row, any batch
    eager = FlowDec(codec, net, None, cfg.replace(backend="torch"))
    batch = frames(3, seed=7)
    together = fd.decorrupt_batch(batch, [None] * 3)
    for i in range(3):
        alone = fd.decorrupt_batch(batch[i : i + 1], [None])[0]
        assert max_level_diff(alone, together[i]) <= 1
        assert max_level_diff(alone, eager.decorrupt(batch[i])) <= 1


@needs_ort
def test_dec_dpm_on_onnxruntime_matches_eager():
    unet = VelocityNetConfig(**{**NET.to_dict(), "prediction": "velocity"})
    model, codec = DPMModel(DPMConfig(unet=unet, num_inference_steps=2), seed=0), tiny_codec()
    f = frames(2, seed=9)
    eager = DecDPM(model, codec).decorrupt_batch(f)
    ort = DecDPM(model, codec, backend="onnxruntime")
    assert max_level_diff(ort.decorrupt_batch(f), eager) <= 1
    assert max_level_diff(ort.decorrupt_batch(f[1:]), eager[1:]) <= 1  # per-row, any batch


def spy_on_graph_calls(monkeypatch) -> list[tuple[str, int, int]]:
    """Record (graph, torch threads, session intra-op threads) at every ONNX Runtime call."""
    from flowdec.backends.onnx_runtime import OrtGraph

    calls, run = [], OrtGraph.__call__

    def spy(self, *inputs):
        out = run(self, *inputs)
        session = self._sessions[next(reversed(self._sessions))][0]
        threads = session.get_session_options().intra_op_num_threads
        calls.append((self.graph, torch.get_num_threads(), threads))
        return out

    monkeypatch.setattr(OrtGraph, "__call__", spy)
    return calls


@pytest.fixture
def two_torch_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@needs_ort
def test_a_frame_runs_torchs_glue_on_one_thread_and_the_sessions_on_torchs_own_count(
    monkeypatch, two_torch_threads
):
    calls = spy_on_graph_calls(monkeypatch)
    codec, net = tiny_codec(), VelocityNet(NET, seed=0).eval()
    fd = FlowDec(
        codec, net, centroids(), FlowDecConfig(steps=2, w_theta=0.0, backend="onnxruntime")
    )
    fd.decorrupt(frames(1)[0])  # the sessions open inside the scope, on its first frame
    fd.decorrupt(frames(1, seed=1)[0], A.FORWARD_25)
    assert {g for g, _, _ in calls} == {"encoder", "unet", "decoder"}
    assert all(torch_n == 1 and session_n == 2 for _, torch_n, session_n in calls)
    assert torch.get_num_threads() == 2  # given back after each frame
    with pytest.raises(FrameError):
        fd.decorrupt(np.zeros((16, 16, 4), np.float32))
    assert torch.get_num_threads() == 2  # and after a refused one


@needs_ort
def test_glue_threads_zero_leaves_torch_alone_and_dec_dpm_scopes_its_frames_too(
    monkeypatch, two_torch_threads
):
    calls = spy_on_graph_calls(monkeypatch)
    codec, net = tiny_codec(), VelocityNet(NET, seed=0).eval()
    cfg = FlowDecConfig(steps=2, temporal_filter=False, backend="onnxruntime", glue_threads=0)
    FlowDec(codec, net, None, cfg).decorrupt(frames(1)[0])
    assert calls and all(torch_n == 2 for _, torch_n, _ in calls)
    calls.clear()
    unet = VelocityNetConfig(**{**NET.to_dict(), "prediction": "velocity"})
    model = DPMModel(DPMConfig(unet=unet, num_inference_steps=2), seed=0)
    DecDPM(model, codec, backend="onnxruntime").decorrupt_batch(frames(2))
    assert calls and all(torch_n == 1 and session_n == 2 for _, torch_n, session_n in calls)
    assert torch.get_num_threads() == 2
    with pytest.raises(ConfigError, match="glue_threads"):
        FlowDecConfig(backend="onnxruntime", glue_threads=-1)
    with pytest.raises(ConfigError, match="glue_threads"):
        DecDPM(model, codec, backend="onnxruntime", glue_threads=-1)


# ---- the cache and the export check ----------------------------------------------------------


@needs_ort
def test_exports_are_cached_by_weights_and_shape_and_bad_files_are_redone(onnx_cache):
    from flowdec.backends.onnx_export import InputSpec, export_graph

    conv = nn.Conv2d(3, 2, 3, padding=1).eval()
    spec = [InputSpec("x", (3, 6, 6))]
    first = export_graph("conv", conv, spec)
    again = export_graph("conv", conv, spec)
    assert not first.reused and again.reused and again.path == first.path
    assert first.max_error <= first.allowed
    side = json.loads(open(first.path[: -len(".onnx")] + ".json").read())
    assert side["weights_sha256"] == first.weights_sha256 and side["inputs"] == [
        ["x", [3, 6, 6], "float32"]
    ]
    other_shape = export_graph("conv", conv, [InputSpec("x", (3, 8, 8))])
    saved = {k: v.clone() for k, v in conv.state_dict().items()}
    with torch.no_grad():
        conv.weight.add_(1.0)
    other_weights = export_graph("conv", conv, spec)
    assert len({first.path, other_shape.path, other_weights.path}) == 3
    with open(first.path, "r+b") as fh:  # damage the cached file: it is exported again
        fh.seek(10)
        fh.write(b"\x00\x01\x02")
    conv.load_state_dict(saved)
    redone = export_graph("conv", conv, spec)
    assert redone.path == first.path and not redone.reused


class _BatchBaked(nn.Module):
    """Reads the batch size as a Python int: the trace bakes the example's batch (2) in."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * int(x.shape[0])


@needs_ort
def test_an_export_that_disagrees_with_eager_is_refused_and_not_cached(onnx_cache):
    from flowdec.backends.onnx_export import InputSpec, export_graph

    before = set(onnx_cache.iterdir())
    with pytest.raises(ExportMismatchError, match="refused") as err:
        export_graph("baked", _BatchBaked(), [InputSpec("x", (2, 4))])
    assert err.value.max_error > err.value.allowed and err.value.graph == "baked"
    assert set(onnx_cache.iterdir()) == before


# ---- the registry / harness path and the command ---------------------------------------------


@needs_ort
def test_the_harness_builds_flowdec_and_dec_dpm_on_the_new_backend(tmp_path):
    from evaluation.harness import cli
    from evaluation.harness.components import build_decorruptor

    codec, net = tiny_codec(), VelocityNet(NET, seed=0).eval()
    FlowDec(codec, net, centroids(), FlowDecConfig(steps=2)).save_pretrained(tmp_path / "fd")
    unet = VelocityNetConfig(**{**NET.to_dict(), "prediction": "velocity"})
    DecDPM(DPMModel(DPMConfig(unet=unet), seed=0), codec).save_pretrained(tmp_path / "dpm")
    parser = __import__("argparse").ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args([
        "--decorruptors", "flowdec,dec-dpm",
        "--decorruptor-arg", f"flowdec.path={tmp_path / 'fd'}",
        "--decorruptor-arg", "flowdec.backend=onnxruntime",
        "--decorruptor-arg", f"dec-dpm.path={tmp_path / 'dpm'}",
        "--decorruptor-arg", "dec-dpm.backend=onnxruntime",
    ])  # fmt: skip
    config = cli.config_from_args(args)
    fd = build_decorruptor("flowdec", config)
    dpm = build_decorruptor("dec-dpm", config)
    assert fd.config.backend == "onnxruntime" and type(fd.velocity).__name__ == "OrtVelocity"
    assert type(dpm._codec).__name__ == "OrtCodec"
    f = frames(1, seed=2)[0]
    eager = FlowDec.from_pretrained(tmp_path / "fd")
    assert max_level_diff(fd.decorrupt(f), eager.decorrupt(f)) <= 1


@needs_ort
def test_flowdec_export_command_exports_then_reuses(tmp_path, capsys):
    from flowdec.cli import main

    codec, net = tiny_codec(), VelocityNet(NET, seed=0).eval()
    FlowDec(codec, net, None, FlowDecConfig(temporal_filter=False)).save_pretrained(tmp_path / "m")
    argv = ["export", "--model", str(tmp_path / "m"), "--no-dpm", "--sizes", "16", "15x16",
            "--cache", str(tmp_path / "cache"), "--json", str(tmp_path / "rows.json")]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "skip 15x16" in out
    rows = json.loads((tmp_path / "rows.json").read_text())
    assert [r["graph"] for r in rows] == ["unet", "encoder", "decoder"]
    assert all(not r["reused"] and r["max_error"] <= r["allowed"] for r in rows)
    assert main(argv) == 0
    assert all(r["reused"] for r in json.loads((tmp_path / "rows.json").read_text()))
