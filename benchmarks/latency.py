"""Latency of FlowDec per frame: codec, each Euler setting, c1-only and full filtering.

Prints milliseconds per frame (median over ``--runs`` timed runs after ``--warmup`` untimed ones,
batch 1) at each frame size, on the CPU and on CUDA when present:

- ``vae encode`` / ``vae decode``: the codec alone;
- ``unet eval``: one velocity-network evaluation;
- ``c1 N steps``: a whole FlowDec c1-only frame (encode + N Euler steps + decode);
- ``full N steps (c3 forced)``: a whole frame with the temporal filter, ``w_theta = 0`` so the c3
  pass runs on every frame after the first (the worst case; the default threshold skips it
  whenever the c1 output already agrees with the action centroid);
- ``dec-dpm (5 DDIM steps)``: a whole frame of the Dec-DPM-style baseline (same codec and U-Net
  size, frame by frame), the paper's competitor class, timed in the same run.

On the CPU in float32 every stage is timed twice, back to back: with the codec and U-Net run as
frozen TorchScript graphs (``graphs = frozen``, opt-in, see ``flowdec/frozen.py``) and in
eager PyTorch (``graphs = eager``, the default of FlowDec and Dec-DPM); the frozen/eager ratio is
printed per stage. ``--graphs frozen`` or ``--graphs eager`` times one of them only.

Timings do not depend on the weights, so without a trained model (``--model`` missing) the
default architectures are timed with random weights. Parameter counts of the codec and U-Net are
printed too. Example::

    .venv/bin/python benchmarks/latency.py --threads 2 --runs 20
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flowdec.actions import AtomicAction  # noqa: E402
from flowdec.centroids import ActionCentroids  # noqa: E402
from flowdec.filter import DEFAULT_MODEL_DIR, FlowDec, FlowDecConfig  # noqa: E402
from flowdec.velocity import VelocityNet, VelocityNetConfig, count_parameters  # noqa: E402


def load_parts(model: Path | None):
    """(codec, net, source) from a model folder, or the default architectures untrained."""
    from flowdec.codec import DEFAULT_CODEC_DIR, LatentCodec, default_codec_config

    if model is not None and (model / "flowdec_config.json").is_file():
        fd = FlowDec.from_pretrained(model)
        return fd.codec, fd.net, f"trained model {model}"
    if DEFAULT_CODEC_DIR.is_dir():
        codec, src = LatentCodec.from_pretrained(DEFAULT_CODEC_DIR), f"codec {DEFAULT_CODEC_DIR}"
    else:
        codec, src = LatentCodec.from_config(default_codec_config(), seed=0), "random codec"
    net = VelocityNet(VelocityNetConfig(latent_channels=codec.latent_channels), seed=0)
    return codec, net, f"{src} + random default U-Net"


def timed(fn, runs: int, warmup: int, sync) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def synthetic_centroids(shape: tuple[int, ...]) -> ActionCentroids:
    c = ActionCentroids()
    rng = np.random.default_rng(0)
    for a in AtomicAction:
        c.update(a, rng.normal(size=(4, *shape)))
    return c


def bench_device(
    codec, net, device: str, dtype: str, sizes, steps_list, runs, warmup, graphs: str
) -> list:
    from flowdec.frozen import freezable

    modes = {"both": [True, False], "frozen": [True], "eager": [False]}[graphs]
    if not freezable(device, getattr(torch, dtype)):
        modes = [False]  # frozen graphs are a CPU float32 path only
    rows: list[dict] = []
    for size in sizes:
        for frozen in modes:
            rows += bench_size(codec, net, device, dtype, size, steps_list, runs, warmup, frozen)
    return rows


def dec_dpm_for(codec, net, device: str, frozen: bool):
    """The shipped Dec-DPM when present, else one of the same U-Net size, random weights."""
    from flowdec.baselines.dpm import (
        CONFIG_NAME,
        DEFAULT_DPM_DIR,
        DecDPM,
        DPMConfig,
        DPMModel,
        load_dec_dpm,
    )

    if (DEFAULT_DPM_DIR / CONFIG_NAME).is_file():
        return load_dec_dpm(DEFAULT_DPM_DIR, device=device, frozen_graphs=frozen)
    model = DPMModel(DPMConfig(unet=net.config), seed=0)
    return DecDPM(model, codec, device=device, frozen_graphs=frozen)


def bench_size(
    codec, net, device: str, dtype: str, size: int, steps_list, runs, warmup, frozen: bool
) -> list:
    """Rows of ms/frame for every stage at one frame size, frozen graphs on or off."""
    rows = []
    dev = torch.device(device)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    frame = np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)
    shape = codec.latent_shape((size, size))
    base = {"device": device, "dtype": dtype, "frozen_graphs": frozen}
    c1 = FlowDec(codec, net, None, FlowDecConfig(**base, temporal_filter=False))
    z = c1.encode(frame[None])

    def add(name, ms):
        rows.append(
            {
                "device": device,
                "dtype": dtype,
                "size": size,
                "stage": name,
                "graphs": "frozen" if frozen else "eager",
                "ms": round(ms, 2),
                "runs": runs,
            }
        )

    add("vae encode", timed(lambda: c1.encode(frame[None]), runs, warmup, sync))
    add("vae decode", timed(lambda: c1.decode(z), runs, warmup, sync))
    ids = torch.ones(1, dtype=torch.long, device=dev)
    t = torch.full((1,), 0.5, device=dev)
    with torch.no_grad():
        add("unet eval", timed(lambda: c1.velocity(z, t, z, z, ids), runs, warmup, sync))
    for steps in steps_list:
        fd = FlowDec(
            codec,
            net,
            None,
            FlowDecConfig(**base, temporal_filter=False, steps=steps),
        )
        add(f"c1 {steps} steps", timed(lambda fd=fd: fd.decorrupt(frame), runs, warmup, sync))
    for steps in steps_list:
        fd = FlowDec(
            codec,
            net,
            synthetic_centroids(shape),
            FlowDecConfig(**base, w_theta=0.0, steps=steps),
        )
        fd.decorrupt(frame)  # first frame: afterwards every frame runs c3

        def step(fd=fd):
            fd.decorrupt(frame, AtomicAction.FORWARD_25)

        ms = timed(step, runs, warmup, sync)
        if not fd.last_stats.c3_ran:
            raise RuntimeError("c3 did not run although w_theta = 0")
        add(f"full {steps} steps (c3 forced)", ms)
    if dtype == "float32":
        dpm = dec_dpm_for(codec, net, device, frozen)
        steps = dpm.model.config.num_inference_steps
        ms = timed(lambda: dpm.decorrupt_batch(frame[None]), runs, warmup, sync)
        add(f"dec-dpm ({steps} DDIM steps)", ms)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL_DIR))
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 224])
    p.add_argument("--steps", type=int, nargs="+", default=[5, 10, 20])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda if present")
    p.add_argument("--json", default=None, help="write the rows here")
    p.add_argument("--graphs", choices=["both", "frozen", "eager"], default="both")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    codec, net, source = load_parts(Path(args.model) if args.model else None)
    codec.eval()
    net.eval()
    devices = args.devices or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    print(f"model: {source}")
    print(
        f"params: codec {codec.num_parameters():,}, U-Net {count_parameters(net):,}; "
        f"torch threads {torch.get_num_threads()}; runs {args.runs} (median), batch 1"
    )
    rows = []
    for device in devices:
        dtypes = ["float32"] + (["bfloat16"] if device.startswith("cuda") else [])
        for dtype in dtypes:
            rows += bench_device(
                codec, net, device, dtype, args.sizes, args.steps, args.runs, args.warmup,
                args.graphs,
            )  # fmt: skip
    eager = {(r["device"], r["dtype"], r["size"], r["stage"]): r["ms"] for r in rows
             if r["graphs"] == "eager"}  # fmt: skip
    head = f"{'device':<6} {'dtype':<9} {'size':>4}  {'stage':<26} {'graphs':<6} {'ms/frame':>9}"
    print(head + "  frozen/eager")
    for r in rows:
        key = (r["device"], r["dtype"], r["size"], r["stage"])
        ratio = f"{r['ms'] / eager[key]:.2f}x" if r["graphs"] == "frozen" and key in eager else ""
        print(
            f"{r['device']:<6} {r['dtype']:<9} {r['size']:>4}  {r['stage']:<26} "
            f"{r['graphs']:<6} {r['ms']:>9.1f}  {ratio}"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "source": source,
                    "rows": rows,
                    "codec_params": codec.num_parameters(),
                    "unet_params": count_parameters(net),
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
