"""FlowDec model folders: save -> load identity, refusal of missing/truncated/mismatched files."""

import json
from pathlib import Path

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


# --- hostile folders (issue 19): limits, types, required keys, finite weights, paths -------------


def _edit(folder, change):
    path = folder / "flowdec_config.json"
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: m["flowdec"].update(seed="abc"), "seed must be an integer"),
        (lambda m: m["flowdec"].update(temporal_filter="false"), "temporal_filter"),
        (lambda m: m["flowdec"].update(steps=True), "steps must be an integer"),
        (lambda m: m["flowdec"].update(steps=10**9), "steps must be an integer in 1..1000"),
        (lambda m: m["flowdec"].pop("w_theta"), r"missing \['w_theta'\]"),
        (lambda m: m["velocity"].update(layers_per_block=1e6), "layers_per_block"),
        (lambda m: m["velocity"].update(layers_per_block=10**6), "layers_per_block"),
        (lambda m: m["velocity"].pop("prediction"), "missing"),
        (lambda m: m.update(codec_dir=42), "codec_dir"),
        (lambda m: m.update(has_centroids="yes"), "has_centroids"),
        (lambda m: m.update(surprise=1), "unknown keys"),
    ],
)
def test_bad_config_values_are_checkpoint_errors(saved, tmp_path, change, match):
    folder = copy_folder(saved[0], tmp_path / "m")
    _edit(folder, change)
    with pytest.raises(CheckpointError, match=match):
        FlowDec.from_pretrained(folder)


def test_overrides_are_typed_and_bounded(saved):
    from flowdec.errors import ConfigError

    for bad in ({"steps": 10**9}, {"history_size": 1.5}, {"seed": "abc"}, {"stepz": 3}):
        with pytest.raises(ConfigError):
            FlowDec.from_pretrained(saved[0], **bad)


def test_deep_or_non_utf8_json_is_refused(saved, tmp_path):
    folder = copy_folder(saved[0], tmp_path / "m")
    path = folder / "flowdec_config.json"
    path.write_text("[" * 100_000 + "]" * 100_000)  # was a RecursionError
    with pytest.raises(CheckpointError, match="deeper"):
        FlowDec.from_pretrained(folder)
    path.write_bytes(b'{"format": "\xff\xfe"}')  # was a UnicodeDecodeError
    with pytest.raises(CheckpointError, match="UTF-8"):
        FlowDec.from_pretrained(folder)


def test_missing_codec_calibration_is_refused(saved, tmp_path):
    for key in ("scaling_factor", "shift"):
        folder = copy_folder(saved[0], tmp_path / key)
        path = folder / "codec" / "config.json"
        meta = json.loads(path.read_text())
        meta["config"].pop(key)  # was silently 1.0 / 0.0
        path.write_text(json.dumps(meta))
        with pytest.raises(CheckpointError, match=key):
            FlowDec.from_pretrained(folder)


def _poison(path, name=None, value=float("nan")):
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(path))
    name = name or next(k for k, v in tensors.items() if v.is_floating_point())
    tensors[name] = tensors[name].clone()
    tensors[name].view(-1)[0] = value
    save_file(tensors, str(path))


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_velocity_weights_are_refused(saved, tmp_path, value):
    folder = copy_folder(saved[0], tmp_path / "m")
    _poison(folder / "velocity.safetensors", value=value)
    with pytest.raises(CheckpointError, match="velocity.safetensors.*NaN or infinite"):
        FlowDec.from_pretrained(folder)


def test_non_finite_centroids_are_refused(saved, tmp_path):
    folder = copy_folder(saved[0], tmp_path / "m")
    _poison(folder / "centroids.safetensors", name=f"mean.{A.FORWARD_25.embedding_id}")
    with pytest.raises(CheckpointError, match="centroids.safetensors.*NaN"):
        FlowDec.from_pretrained(folder)


def test_broken_weights_in_memory_never_reach_the_agent(saved):
    from flowdec.errors import DecorruptorError

    fd = FlowDec.from_pretrained(saved[0])
    with torch.no_grad():
        next(fd.net.parameters()).fill_(float("nan"))
    with pytest.raises(DecorruptorError, match="non-finite"):
        fd.decorrupt(saved[2][0])
    assert fd.state() is None  # nothing of the failed frame was kept


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("codec_dir", "ABSOLUTE"),
        ("velocity_file", "ABSOLUTE"),
        ("codec_dir", "../other/codec"),
        ("velocity_file", "../other/velocity.safetensors"),
    ],
)
def test_files_outside_the_model_folder_are_refused(saved, tmp_path, key, value):
    other = copy_folder(saved[0], tmp_path / "other")
    folder = copy_folder(saved[0], tmp_path / "m")
    target = other / ("codec" if key == "codec_dir" else "velocity.safetensors")
    _edit(folder, lambda m: m.update({key: str(target) if value == "ABSOLUTE" else value}))
    with pytest.raises(CheckpointError, match="absolute|leaves the model folder"):
        FlowDec.from_pretrained(folder)


@pytest.mark.parametrize("name", ["velocity.safetensors", "codec", "centroids.safetensors"])
def test_symlinks_out_of_the_model_folder_are_refused(saved, tmp_path, name):
    other = copy_folder(saved[0], tmp_path / "other")
    folder = copy_folder(saved[0], tmp_path / "m")
    path = folder / name
    if path.is_dir():
        import shutil

        shutil.rmtree(path)
    else:
        path.unlink()
    path.symlink_to(other / name)
    with pytest.raises(CheckpointError, match="outside the model folder"):
        FlowDec.from_pretrained(folder)


def test_a_load_records_the_hash_of_every_file_it_read(saved):
    from flowdec.checkpoint import sha256_file

    fd = FlowDec.from_pretrained(saved[0])
    names = sorted(
        p.relative_to(saved[0].resolve()).as_posix() for p in map(Path, fd.checkpoint_files)
    )
    assert names == [
        "centroids.json",
        "centroids.safetensors",
        "codec/codec.safetensors",
        "codec/config.json",
        "flowdec_config.json",
        "velocity.safetensors",
    ]
    assert all(sha256_file(p) == sha for p, sha in fd.checkpoint_files.items())


def test_saved_configs_leave_runtime_settings_out(saved):
    meta = json.loads((saved[0] / "flowdec_config.json").read_text())
    model_settings = {
        "t_theta", "steps", "w_theta", "seed", "temporal_filter", "canonicalise", "noise_scale",
        "veil_correction", "input_blend",
    }  # fmt: skip
    assert set(meta["flowdec"]) == model_settings
    shipped = json.loads(
        (__import__("flowdec.filter").filter.DEFAULT_MODEL_DIR / "flowdec_config.json").read_text()
    )
    assert "device" not in shipped["flowdec"] and "dtype" not in shipped["flowdec"]


# ---- every network's loader against the same hostile folders (issue 19, items 4-6) ----------


def _save_flowdec(folder):
    build().save_pretrained(folder)


def _save_codec(folder):
    build().codec.save_pretrained(folder)


def _save_dpm(folder):
    from flowdec.baselines.dpm import DecDPM, DPMConfig, DPMModel

    fd = build()
    unet = fd.net.config.replace(prediction="velocity")  # Dec-DPM's U-Net predicts v
    model = DPMModel(DPMConfig(unet=unet, num_train_timesteps=100), seed=0)
    DecDPM(model, fd.codec).save_pretrained(folder)


def _save_lm(folder):
    from test_harness_fakes import TINY_LM_AGENT

    from policies.lm_agent import LMAgentConfig, LMNavModel, build_tokenizer
    from policies.lm_agent.checkpoint import save_checkpoint

    torch.manual_seed(0)
    model = LMNavModel(LMAgentConfig(**TINY_LM_AGENT), build_tokenizer(["go to the goal"]))
    save_checkpoint(model, folder)


def _save_light(folder):
    from flowdec.light_decoder import LightDecoder, LightDecoderConfig

    cfg = LightDecoderConfig(latent_channels=4, channels=(16, 8), blocks=(1, 0))
    LightDecoder(cfg, seed=0).save_pretrained(folder)


def _save_veil(folder):
    from flowdec.veil import VeilConfig, VeilCorrector, VeilNet

    VeilCorrector(VeilNet(8), VeilConfig(hidden=8)).save(folder)


def _load_veil(folder):
    from flowdec.veil import VeilCorrector

    return VeilCorrector.load(folder)


def _save_blend(folder):
    from flowdec.input_blend import BlendConfig, InputBlend

    config = BlendConfig(hidden=8)
    InputBlend(InputBlend.build_net(config), config).save(folder)


def _load_blend(folder):
    from flowdec.input_blend import InputBlend

    return InputBlend.load(folder)


def _load_dpm(folder):
    from flowdec.baselines.dpm import DecDPM

    return DecDPM.from_pretrained(folder)


def _load_lm(folder):
    from policies.lm_agent.checkpoint import load_checkpoint

    return load_checkpoint(folder)


def _load_light(folder):
    from flowdec.light_decoder import load_light_decoder

    return load_light_decoder(folder)


def _pop(*keys):
    """Drop ``keys[-1]`` from the JSON object reached through ``keys[:-1]``."""

    def change(meta):
        for key in keys[:-1]:
            meta = meta[key]
        meta.pop(keys[-1])

    return change


def _put(*keys, value):
    def change(meta):
        for key in keys[:-1]:
            meta = meta[key]
        meta[keys[-1]] = value

    return change


#: name -> (save(folder), load(folder), config file, weights file, a required (calibrated where
#: the network has one) key dropped, a field given the wrong type, what the wrong type's error says)
NETWORKS = {
    "velocity-net": (
        _save_flowdec, FlowDec.from_pretrained, "flowdec_config.json", "velocity.safetensors",
        _pop("flowdec", "w_theta"), _put("velocity", "layers_per_block", value=1.5),
        "layers_per_block must be an integer",
    ),
    "codec": (
        _save_codec, LatentCodec.from_pretrained, "config.json", "codec.safetensors",
        _pop("config", "scaling_factor"), _put("config", "latent_channels", value="4"),
        "latent_channels must be an integer",
    ),
    "dec-dpm-unet": (
        _save_dpm, _load_dpm, "dpm_config.json", "unet.safetensors",
        _pop("config", "prediction_type"), _put("config", "unet", "attention", value="false"),
        "attention must be true or false",
    ),
    "lm-agent": (
        _save_lm, _load_lm, "config.json", "model.safetensors",
        _pop("stop_margin"), _put("d_model", value="abc"), "d_model must be an integer",
    ),
    "light-decoder": (
        _save_light, _load_light, "light_decoder.json", "light_decoder.safetensors",
        _pop("config", "channels"), _put("config", "blocks", value=[1, "0"]),
        r"blocks\[1\] must be an integer",
    ),
    "veil": (
        _save_veil, _load_veil, "veil.json", "veil.safetensors",
        _pop("config", "gate_low"), _put("config", "hidden", value="8"),
        "hidden must be an integer",
    ),
    "blend": (
        _save_blend, _load_blend, "blend.json", "blend.safetensors",
        _pop("config", "band_sigma"), _put("config", "band_side", value="128"),
        "band_side must be an integer",
    ),
}  # fmt: skip
FAULTS = ("non_finite", "symlink_out", "deep_json", "non_utf8", "missing_key", "wrong_type")


@pytest.fixture(scope="module")
def network_folders(tmp_path_factory):
    """One saved folder per network (tests copy it before breaking it)."""
    out = {}
    for name, (save, *_rest) in NETWORKS.items():
        folder = tmp_path_factory.mktemp(name)
        save(folder)
        out[name] = folder
    return out


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("network", list(NETWORKS))
def test_every_network_loader_refuses_a_hostile_folder(network_folders, tmp_path, network, fault):
    _, load, config_file, weights_file, drop_key, wrong_type, type_error = NETWORKS[network]
    load(network_folders[network])  # the intact folder loads
    folder = copy_folder(network_folders[network], tmp_path / "m")
    config, weights = folder / config_file, folder / weights_file
    if fault == "non_finite":  # was loaded without a word: constant frames, a silent agent
        _poison(weights, value=float("nan"))
        match = f"{weights_file}.*NaN or infinite"
    elif fault == "symlink_out":  # was loaded from elsewhere
        other = copy_folder(network_folders[network], tmp_path / "other")
        weights.unlink()
        weights.symlink_to(other / weights_file)
        match = "outside the model folder"
    elif fault == "deep_json":  # was a RecursionError
        config.write_text('{"a": ' + "[" * 50_000 + "]" * 50_000 + "}")
        match = "deeper than"
    elif fault == "non_utf8":  # was a UnicodeDecodeError
        config.write_bytes(b'{"format": "\xff\xfe"}')
        match = "UTF-8"
    else:
        meta = json.loads(config.read_text())
        (drop_key if fault == "missing_key" else wrong_type)(meta)
        config.write_text(json.dumps(meta))
        match = "missing" if fault == "missing_key" else type_error
    with pytest.raises(CheckpointError, match=match):
        load(folder)


def test_lm_agent_tokenizer_file_is_read_with_the_json_limits(network_folders, tmp_path):
    from policies.lm_agent.checkpoint import load_checkpoint

    deep = b'{"model": ' + b"[" * 50_000 + b"]" * 50_000 + b"}"
    for raw, match in ((deep, "deeper than"), (b'{"a": "\xff"}', "UTF-8")):
        folder = copy_folder(network_folders["lm-agent"], tmp_path / f"m{len(raw)}")
        (folder / "tokenizer.json").write_bytes(raw)
        with pytest.raises(CheckpointError, match=match):
            load_checkpoint(folder)


def test_flowdec_with_the_light_decoder_hashes_the_light_decoder_files(saved, tmp_path):
    folder = copy_folder(saved[0], tmp_path / "m")
    _save_light(folder / "codec")
    fd = FlowDec.from_pretrained(folder, decoder="light")
    names = {Path(p).name for p in fd.checkpoint_files}
    assert {"light_decoder.json", "light_decoder.safetensors"} <= names
    assert "light_decoder.json" not in {
        Path(p).name for p in FlowDec.from_pretrained(folder).checkpoint_files
    }


def test_shipped_model_folders_load_under_the_strict_loaders():
    from flowdec.baselines.dpm import DEFAULT_DPM_DIR, DecDPM
    from flowdec.filter import DEFAULT_MODEL_DIR
    from policies.lm_agent.checkpoint import load_checkpoint

    pretrained = DEFAULT_MODEL_DIR.parent
    fd = FlowDec.from_pretrained()
    assert fd.config.w_theta != FlowDecConfig().w_theta  # the calibrated value, not the default
    assert fd.config.backend == "torch"  # a runtime choice: not stated by the saved config
    LatentCodec.from_pretrained(pretrained / "codec-miniworld-128")
    if DEFAULT_DPM_DIR.is_dir():
        DecDPM.from_pretrained(DEFAULT_DPM_DIR)
    lm_dir = Path(__file__).resolve().parent.parent / "policies"
    load_checkpoint(lm_dir / "pretrained" / "lm-agent")
