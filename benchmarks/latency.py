"""Latency of FlowDec, Dec-DPM and NLM per backend, in one interleaved run, with FLOP rates.

Every case below is timed once per round, all cases in one round (reversed every other round),
so that a change in the machine's load hits every case alike; the table gives the median (and
the mean) over ``--runs`` rounds (``--large-runs`` for frames above 256x256) after one untimed
round (which also exports the ONNX graphs on first use). Cases, per frame size and backend:

- ``encode`` / ``decode`` / ``light decode``: the codec alone (the light decoder when the codec
  folder has one); ``unet``: one velocity-network evaluation;
- ``c1``: a whole FlowDec c1-only frame (encode, ``--steps`` Euler steps, decode);
- ``full``: a whole FlowDec frame with the model's calibrated ``w_theta``, on the current frame
  of a real (previous, current, action) pair after its previous frame (untimed), both corrupted
  by ``--corruption``; the share of frames whose c3 pass ran is printed;
- ``full c3 forced``: ``w_theta = 0``, so c3 runs on every frame (the worst case);
- ``dec-dpm``: the Dec-DPM baseline (5 DDIM steps, same codec and U-Net size);
- ``c1 xB`` / ``full xB``: ``--streams`` B streams in one batched call (ms per call; the
  per-stream rate is frames/s each stream gets);
- ``nlm``: the tuned OpenCV non-local means (no backend).

Backends: ``torch`` (eager), ``onnxruntime`` (:mod:`flowdec.backends`, the shipped settings:
``--threads`` intra-op threads, the torch work between the sessions' calls on one thread,
:attr:`~flowdec.filter.FlowDecConfig.glue_threads`) and ``onnxruntime-glue-all`` (the same
sessions with ``glue_threads=0``: torch keeps ``--threads`` threads between the calls, as
before that setting existed), ``onnxruntime-no-veil`` (the shipped ONNX settings with the
model's veil correction off, :mod:`flowdec.veil`: what the correction costs),
``onnxruntime-no-blend`` (the same with the input blend off, :mod:`flowdec.input_blend`).
``torch-frozen`` (TorchScript graphs) can be added with ``--backends``.

Throughput: ``GFLOP`` per call is counted with torch's ``FlopCounterMode`` on the eager
networks (for ``full``, c1 plus the c3 share of the extra U-Net evaluations; whole frames of
another size than the model's working size count the networks at the working size, where they
run, and not the guided upsampling); ``GFLOP/s`` is that
over the measured time and ``% mm`` its share of the machine's measured 1024x1024 fp32 matmul
rate at ``--threads`` threads (measured at the start and the end of the run). Frames come from
``--data`` (a ``flowdec collect`` folder), resized to each size; a size that is not a multiple of
the model's frame factor is skipped with the reason printed. Example::

    .venv/bin/python benchmarks/latency.py --threads 2 --sizes 128 224 480x640 --json out.json
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from flowdec.filter import DEFAULT_MODEL_DIR, FlowDec  # noqa: E402

BACKENDS = (
    "torch", "torch-frozen", "onnxruntime", "onnxruntime-glue-all", "onnxruntime-no-veil",
    "onnxruntime-no-blend",
)  # fmt: skip


@dataclass
class Case:
    """One timed call: ``setup()`` untimed, then ``fn()`` timed; ``frames`` frames per call."""

    size: str
    name: str
    backend: str
    fn: object
    setup: object = None
    frames: int = 1
    times: list = field(default_factory=list)
    c3: list = field(default_factory=list)
    stats_of: object = None  # the FlowDec whose last_batch_stats tell whether c3 ran


def matmul_gflops(threads: int, n: int = 1024, runs: int = 20) -> float:
    """Median fp32 GFLOP/s of an n x n matmul at ``threads`` torch threads."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        a @ b
        ts.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(ts) / 1e9


def gflop(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def parse_size(text: str) -> tuple[int, int]:
    from flowdec.backends.export_cli import parse_size as parse

    return parse(text)


def load_frames(data: str | None, n: int, corruption: str, severity: int):
    """(previous, current, actions) corrupted, 128-px frames from ``data`` (random if None)."""
    from evaluation.corruptions import corrupt
    from flowdec.actions import AtomicAction

    if data and Path(data).is_dir():
        from evaluation.collect import iter_pairs

        prev, cur, acts = [], [], []
        for pair in iter_pairs(data, seed=0):
            prev.append(pair.previous)
            cur.append(pair.current)
            acts.append(pair.action)
            if len(acts) >= n:
                break
        prev, cur = np.stack(prev), np.stack(cur)
        source = f"{len(acts)} pairs of {data}"
    else:
        rng = np.random.default_rng(0)
        prev = rng.integers(0, 256, (n, 128, 128, 3), dtype=np.uint8)
        cur = rng.integers(0, 256, (n, 128, 128, 3), dtype=np.uint8)
        acts, source = [AtomicAction.FORWARD_25] * n, "random frames (no --data)"
    if corruption != "clean":
        prev = np.stack([corrupt(f, corruption, severity, seed=i) for i, f in enumerate(prev)])
        cur = np.stack([corrupt(f, corruption, severity, seed=99 + i) for i, f in enumerate(cur)])
    return prev, cur, acts, source


def resize(frames: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    if frames.shape[1:3] == hw:
        return frames
    return np.stack([cv2.resize(f, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) for f in frames])


def backend_kwargs(backend: str) -> dict:
    """What a benchmarked backend name sets on the networks (FlowDec and Dec-DPM alike)."""
    if backend == "torch-frozen":
        return {"frozen_graphs": True}
    if not backend.startswith("onnxruntime"):
        return {}
    return {"backend": "onnxruntime", "glue_threads": 0 if backend.endswith("glue-all") else 1}


def build_flowdecs(model: str, backend: str, steps: int) -> dict[str, FlowDec]:
    kw = {"steps": steps, **backend_kwargs(backend)}
    if backend == "onnxruntime-no-veil":
        kw["veil_correction"] = False
    if backend == "onnxruntime-no-blend":
        kw["input_blend"] = False
    fds = {
        "c1": FlowDec.from_pretrained(model, temporal_filter=False, **kw),
        "full": FlowDec.from_pretrained(model, **kw),
        "forced": FlowDec.from_pretrained(model, w_theta=0.0, **kw),
    }
    return fds


def size_cases(size, hw, backend, fds, dpm, light, frames, streams, runs_pairs) -> list[Case]:
    """The cases of one frame size and backend."""
    from flowdec.actions import AtomicAction
    from flowdec.backends import glue_scope

    prev, cur, acts = frames
    tag = f"{hw[0]}x{hw[1]}"
    c1, full, forced = fds["c1"], fds["full"], fds["forced"]
    f0 = cur[:1]
    z = c1.encode(f0)
    t = torch.full((1,), 0.5)
    ids = torch.ones(1, dtype=torch.long)

    def scoped(fn):  # a network alone, with its backend's glue threads as a frame has them
        def run():
            with glue_scope(c1.config.backend, c1.config.glue_threads):
                return fn()

        return run

    cases = [
        Case(tag, "encode", backend, scoped(lambda: c1.encode(f0))),
        Case(tag, "decode", backend, scoped(lambda: c1.decode(z))),
        Case(tag, "unet", backend, scoped(lambda: c1.velocity(z, t, z, z, ids))),
    ]
    if light is not None:
        cases.append(Case(tag, "light decode", backend, lambda: light.decode(z)))
    cases.append(Case(tag, "c1", backend, lambda: c1.decorrupt(f0[0])))
    counter = {"i": 0}

    def full_setup(fd=full):
        i = counter["i"] = (counter["i"] + 1) % runs_pairs
        fd.reset()
        fd.decorrupt(prev[i])

    def full_fn(fd=full):
        fd.decorrupt(cur[counter["i"]], acts[counter["i"]])

    cases.append(Case(tag, "full", backend, full_fn, full_setup, stats_of=full))

    def forced_setup():
        forced.reset()
        forced.decorrupt(prev[0])

    cases.append(
        Case(
            tag,
            "full c3 forced",
            backend,
            lambda: forced.decorrupt(cur[0], AtomicAction.FORWARD_25),
            forced_setup,
            stats_of=forced,
        )
    )
    if dpm is not None:
        cases.append(Case(tag, "dec-dpm", backend, lambda: dpm.decorrupt_batch(f0)))
    if streams > 1:
        b = streams
        ids_b = list(range(b))
        cases.append(
            Case(tag, f"c1 x{b}", backend, lambda: c1.restore_batch(cur[:b], [None] * b), frames=b)
        )

        def batch_setup():
            full.reset()
            full.restore_batch(prev[:b], [None] * b, ids_b)

        cases.append(
            Case(
                tag,
                f"full x{b}",
                backend,
                lambda: full.restore_batch(cur[:b], acts[:b], ids_b),
                batch_setup,
                frames=b,
                stats_of=full,
            )
        )
    return cases


@contextlib.contextmanager
def torch_threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def time_case(case: Case, threads: int, record: bool) -> None:
    if case.setup is not None:
        case.setup()
    with torch_threads(threads), torch.no_grad():
        t0 = time.perf_counter()
        case.fn()
        ms = (time.perf_counter() - t0) * 1e3
    if record:
        case.times.append(ms)
        if case.stats_of is not None:
            stats = case.stats_of.last_batch_stats
            case.c3.append(sum(s.c3_ran for s in stats) / len(stats))


def flops_of(cases: list[Case], eager: dict, steps: int, dpm_steps: int) -> dict:
    """GFLOP per call of each case name at one size, from the eager networks."""
    out = {name: eager[name] for name in ("encode", "decode", "unet")}
    # whole frames: the networks at the working size (the frame's own size when it is that)
    enc, dec, unet = (eager["pipeline"][name] for name in ("encode", "decode", "unet"))
    out["c1"] = enc + steps * unet + dec
    # Dec-DPM runs at the frame's own size
    out["dec-dpm"] = out["encode"] + dpm_steps * out["unet"] + out["decode"]
    if "light decode" in eager:
        out["light decode"] = eager["light decode"]
    for case in cases:
        if case.name.startswith("full"):
            share = statistics.mean(case.c3) if case.c3 else 0.0
            per = out["c1"] + share * steps * unet
            out[(case.backend, case.name)] = per * case.frames
        elif case.name.startswith("c1 x"):
            out[case.name] = out["c1"] * case.frames
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=str(DEFAULT_MODEL_DIR))
    p.add_argument("--data", default="data/pairs-val_unseen", help="frames (random if missing)")
    p.add_argument("--pairs", type=int, default=16, help="pairs cycled through by `full`")
    p.add_argument("--corruption", default="gaussian_noise")
    p.add_argument("--severity", type=int, default=3)
    p.add_argument("--sizes", nargs="+", default=["128", "224", "480x640"])
    p.add_argument("--backends", nargs="+", choices=BACKENDS,
                   default=["torch", "onnxruntime", "onnxruntime-glue-all"])  # fmt: skip
    p.add_argument("--steps", type=int, default=3, help="Euler steps")
    p.add_argument("--streams", type=int, default=4, help="streams of the batched cases")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--large-runs", type=int, default=3, help="runs above 256x256")
    p.add_argument("--large-cases", nargs="+", default=None,
                   help="time only these cases above 256x256 (default: all)")  # fmt: skip
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-dpm", action="store_true")
    p.add_argument("--light", action="store_true", help="time the codec's light decoder too")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from flowdec.baselines.classical import NLMDecorruptor
    from flowdec.baselines.dpm import CONFIG_NAME, DEFAULT_DPM_DIR, load_dec_dpm
    from flowdec.light_decoder import LightDecoderCodec, light_decoder_for

    load0 = os.getloadavg()
    mm0 = matmul_gflops(args.threads)
    prev, cur, acts, source = load_frames(
        args.data, max(args.pairs, args.streams), args.corruption, args.severity
    )
    ref = FlowDec.from_pretrained(args.model, temporal_filter=False, steps=args.steps)
    light_module = light_decoder_for(ref.codec) if args.light else None
    nlm = NLMDecorruptor()
    has_dpm = not args.no_dpm and (DEFAULT_DPM_DIR / CONFIG_NAME).is_file()
    print(f"model {args.model}: w_theta {ref.config.w_theta:.3f} (calibrated), {args.steps} "
          f"Euler steps; frames: {source}, {args.corruption} severity {args.severity}")  # fmt: skip
    print(f"torch threads {args.threads}; load average {load0[0]:.2f} {load0[1]:.2f} "
          f"{load0[2]:.2f}; 1024 matmul {mm0:.1f} GFLOP/s")  # fmt: skip
    per_backend = {}
    for backend in args.backends:
        dpm = None
        if has_dpm:
            dpm = load_dec_dpm(DEFAULT_DPM_DIR, **backend_kwargs(backend))
        per_backend[backend] = (build_flowdecs(args.model, backend, args.steps), dpm)
    cases: list[Case] = []
    eager_flops: dict[str, dict] = {}
    dpm_steps = 5
    for text in args.sizes:
        hw = parse_size(text)
        m = ref.frame_multiple
        tag = f"{hw[0]}x{hw[1]}"
        if hw[0] % m or hw[1] % m:
            print(f"skip {tag}: not a multiple of {m} (the model's frame factor); resize first")
            continue
        frames = (resize(prev, hw), resize(cur, hw), acts)
        streams = args.streams if hw[0] * hw[1] <= 224 * 224 else 1
        if streams != args.streams:
            print(f"{tag}: no batched cases (x{args.streams} streams would take too long here)")
        n_pairs = min(args.pairs, len(acts))
        for backend in args.backends:
            fds, dpm = per_backend[backend]
            light = None
            if light_module is not None:
                if backend.startswith("onnxruntime"):
                    from flowdec.backends.onnx_runtime import OrtCodec

                    light = OrtCodec(ref.codec, light_module)
                else:
                    light = LightDecoderCodec(ref.codec, light_module)
            new = size_cases(tag, hw, backend, fds, dpm, light, frames, streams, n_pairs)
            if args.large_cases and hw[0] * hw[1] > 256 * 256:
                new = [c for c in new if c.name in args.large_cases]
            cases += new
        f0 = frames[1][:1]
        cases.append(Case(tag, "nlm", "-", lambda f0=f0: nlm.decorrupt(f0[0])))
        z = ref.encode(f0)
        t = torch.full((1,), 0.5)
        ids = torch.ones(1, dtype=torch.long)
        ef = {
            "encode": gflop(lambda f0=f0: ref.encode(f0)),
            "decode": gflop(lambda z=z: ref.decode(z)),
            "unet": gflop(lambda z=z, t=t, ids=ids: ref.net(z, t, z, z, ids)),
        }
        ef["pipeline"] = ef
        if ref.resolution is not None and ref.resolution.needs_resize(*hw):
            # a whole frame runs its networks at the working size (flowdec.resolution)
            w0 = resize(f0, (ref.resolution.size, ref.resolution.size))
            zw = ref.encode(w0)
            ef["pipeline"] = {
                "encode": gflop(lambda w0=w0: ref.encode(w0)),
                "decode": gflop(lambda zw=zw: ref.decode(zw)),
                "unet": gflop(lambda zw=zw, t=t, ids=ids: ref.net(zw, t, zw, zw, ids)),
            }
        if light_module is not None:
            ef["light decode"] = gflop(lambda z=z: light_module(z))
        if has_dpm:
            dpm_steps = per_backend[args.backends[0]][1].model.config.num_inference_steps
        eager_flops[tag] = ef

    print(f"{len(cases)} cases; first round untimed (exports ONNX graphs on first use)")
    t_start = time.perf_counter()
    for case in cases:
        time_case(case, args.threads, record=False)
    large = {c.size for c in cases if np.prod([int(v) for v in c.size.split("x")]) > 256 * 256}
    for r in range(max(args.runs, args.large_runs)):
        order = cases if r % 2 == 0 else cases[::-1]
        for case in order:
            n = args.large_runs if case.size in large else args.runs
            if r < n:
                time_case(case, args.threads, record=True)
    wall = time.perf_counter() - t_start
    load1 = os.getloadavg()
    mm1 = matmul_gflops(args.threads)
    mm = max(mm0, mm1)

    rows = []
    for tag, ef in eager_flops.items():
        size_cases_ = [c for c in cases if c.size == tag]
        fl = flops_of(size_cases_, ef, args.steps, dpm_steps)
        eager_ms = {c.name: statistics.median(c.times) for c in size_cases_ if c.backend == "torch"}
        nlm_ms = next(statistics.median(c.times) for c in size_cases_ if c.name == "nlm")
        for c in size_cases_:
            ms = statistics.median(c.times)
            g = fl.get((c.backend, c.name), fl.get(c.name))
            row = {
                "size": tag,
                "case": c.name,
                "backend": c.backend,
                "ms_per_call": round(ms, 2),
                "ms_per_frame": round(ms / c.frames, 2),
                # the mean counts the rounds whose frame went to the c3 pass, which the median
                # of ``full`` hides when that share is small
                "ms_per_frame_mean": round(statistics.mean(c.times) / c.frames, 2),
                "streams": c.frames,
                "fps_per_stream": round(1e3 / ms, 2),
                "runs": len(c.times),
                "gflop": None if g is None else round(g, 3),
                "gflops": None if g is None else round(g / (ms / 1e3), 1),
                "frac_matmul": None if g is None else round(g / (ms / 1e3) / mm, 3),
                "vs_eager": round(ms / eager_ms[c.name], 3) if c.name in eager_ms else None,
                "vs_nlm": round(ms / nlm_ms, 2),
                "c3_share": round(statistics.mean(c.c3), 3) if c.c3 else None,
            }
            rows.append(row)
    head = (
        f"{'size':>7} {'case':<15} {'backend':<18} {'ms/call':>8} {'ms/frame':>8} {'mean':>7} "
        f"{'fps/strm':>8} {'GFLOP':>6} {'GFLOP/s':>7} {'%mm':>5} {'/eager':>6} {'/nlm':>5} c3"
    )
    print(head)
    for r in rows:
        gf = "" if r["gflop"] is None else f"{r['gflop']:6.2f}"
        gs = "" if r["gflops"] is None else f"{r['gflops']:7.1f}"
        fr = "" if r["frac_matmul"] is None else f"{100 * r['frac_matmul']:5.1f}"
        ve = "" if r["vs_eager"] is None else f"{r['vs_eager']:6.2f}"
        c3 = "" if r["c3_share"] is None else f"{r['c3_share']:.2f}"
        print(
            f"{r['size']:>7} {r['case']:<15} {r['backend']:<18} {r['ms_per_call']:8.1f} "
            f"{r['ms_per_frame']:8.1f} {r['ms_per_frame_mean']:7.1f} {r['fps_per_stream']:8.2f} "
            f"{gf:>6} {gs:>7} {fr:>5} "
            f"{ve:>6} {r['vs_nlm']:5.2f} {c3}"
        )
    print(
        f"\n{wall:.0f} s of timing; load average at start {load0[0]:.2f}, at end {load1[0]:.2f}; "
        f"matmul {mm0:.1f} / {mm1:.1f} GFLOP/s (start / end; %mm uses {mm:.1f})"
    )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "rows": rows,
                    "matmul_gflops": [mm0, mm1],
                    "load_average": [load0, load1],
                    "threads": args.threads,
                    "steps": args.steps,
                    "w_theta": ref.config.w_theta,
                    "frames": source,
                    "corruption": [args.corruption, args.severity],
                    "wall_s": wall,
                },
                indent=2,
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
