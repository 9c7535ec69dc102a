"""``flowdec demo``: the README's main command, a short wrapped-vs-unwrapped evaluation.

On the embedded default world (MiniWorld houses, the val_unseen-near split: unseen houses at the
calibrated difficulty the shipped LM agent is trained for, see ``evaluation/world/README.md``),
the unwrapped agent against FlowDec (and non-local means), a few corruptions at severity 3 plus
clean, on 2 CPU cores in under 10 minutes. It measures two things and says which differences
are significant:

- **paired decision fidelity** (:mod:`evaluation.harness.fidelity`): each arm replayed along the
  clean agent's own trajectory; the share of steps on which the agent, shown that arm's frames,
  decides as it does on clean frames, and the restoration PSNR of those same frames, over
  :data:`DEMO_FIDELITY_EPISODES` episodes with intervals. Every arm sees identical frames, so
  a few hundred paired frames already separate the methods;
- a small closed-loop success-rate table (:data:`DEMO_EPISODES` episodes per condition: too
  few to tell methods apart, and the demo says so).

It uses what this checkout has, and says what it fell back to, never faking a result:

- agent: the shipped LM agent (``policies/pretrained/lm-agent``); without it the privileged
  oracle text agent (which ignores the pixels, so corruptions cannot change its success rate:
  the table then shows the pipeline, warp error and cost, not robustness); without that, the
  random text agent.
- decorruptors: FlowDec's shipped weights (``flowdec/pretrained/...``) when they load; the
  classical non-local means baseline always.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

from evaluation.harness.config import CLEAN, UNWRAPPED, EvalConfig
from flowdec.errors import ConfigError, FlowDecError

DEMO_CORRUPTIONS: tuple[str, ...] = (CLEAN, "gaussian_noise", "fog", "contrast")
DEMO_EPISODES = 4
#: Episodes of the decision-fidelity replay, and its steps per episode.
DEMO_FIDELITY_EPISODES = 12
DEMO_FIDELITY_STEPS = 40
DEMO_MAX_STEPS = 120
#: Warp error on the first few episodes of each arm only (it costs about an env step per step).
DEMO_WARP_EPISODES = 3
#: Decorruptors the demo tries, in order; missing ones are reported and skipped.
DEMO_DECORRUPTORS: tuple[str, ...] = ("flowdec", "nlm")
#: FlowDec with 3 Euler steps: on the shipped weights the best PSNR and the least time
#: (``docs/benchmark/quality_3steps.json``).
DEMO_DECORRUPTOR_KWARGS: dict[str, dict] = {"flowdec": {"steps": 3}}
#: FlowDec's backend when ONNX Runtime is installed (the ``onnx`` extra): the same records as
#: eager torch within tolerance at about 0.6x its time per frame (``docs/benchmark/issue21/``).
DEMO_FAST_BACKEND = "onnxruntime"


def demo_decorruptor_kwargs() -> dict[str, dict]:
    """The demo's decorruptor arguments: :data:`DEMO_DECORRUPTOR_KWARGS`, with FlowDec on
    :data:`DEMO_FAST_BACKEND` where its package is installed (eager torch otherwise)."""
    import importlib.util

    kwargs = {k: dict(v) for k, v in DEMO_DECORRUPTOR_KWARGS.items()}
    if importlib.util.find_spec(DEMO_FAST_BACKEND) is not None:
        kwargs.setdefault("flowdec", {})["backend"] = DEMO_FAST_BACKEND
    return kwargs


#: Agents the demo tries, best first.
DEMO_AGENTS: tuple[str, ...] = ("lm-agent", "oracle-text", "random-text")
#: Unseen houses at the difficulty the shipped LM agent was trained on (4-8 m, 0-1 rooms).
DEMO_SPLIT = "val_unseen-near"
#: The world the demo runs in (the embedded default).
DEMO_ENV = "evaluation.world:VLNEnv"
DEMO_EPISODE_SOURCE = "evaluation.world:episodes_for_split"
AGENT_NOTES = {
    "oracle-text": "the privileged oracle text agent reads the env, not the pixels: corruptions "
    "cannot change its success rate, so this run shows the pipeline, warp error and latency, "
    "not robustness",
    "random-text": "the random text agent ignores the pixels: success rates here are a floor, "
    "not a robustness measurement",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="parent folder of demo runs")
    parser.add_argument(
        "--episodes", type=int, default=DEMO_EPISODES, help="closed-loop episodes per condition"
    )
    parser.add_argument(
        "--fidelity-episodes",
        type=int,
        default=DEMO_FIDELITY_EPISODES,
        help="episodes of the decision-fidelity replay (0: skip it)",
    )
    parser.add_argument("--fidelity-steps", type=int, default=DEMO_FIDELITY_STEPS)
    parser.add_argument("--corruptions", default=",".join(DEMO_CORRUPTIONS))
    parser.add_argument("--agent", help="force an agent (registered name or pkg.mod:factory)")
    parser.add_argument("--decorruptors", help="force the wrapped arms (comma list)")
    parser.add_argument("--frame-size", type=int, default=128)
    parser.add_argument("--max-steps", type=int, default=DEMO_MAX_STEPS)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--no-progress", action="store_true")


def say(text: str) -> None:
    print(f"flowdec demo: {text}", flush=True)


def choose_agent(base: EvalConfig, forced: str | None) -> tuple[EvalConfig, list[str]]:
    """The first agent that builds (and the turn unit its checkpoint uses); notes on fallbacks."""
    from evaluation.harness.agents import build_agent
    from evaluation.harness.components import build_env

    notes: list[str] = []
    env = None
    try:
        for name in [forced] if forced else list(DEMO_AGENTS):
            for unit in (base.turn_unit, 30 if base.turn_unit == 15 else 15):
                cfg = base.replace(agent=name, turn_unit=unit)
                try:
                    if env is None or env.turn_unit != unit:
                        env = build_env(cfg)
                    build_agent(name, env, unit, 0, {})
                except (FlowDecError, ImportError, OSError) as err:
                    reason = str(err).splitlines()[0]
                    if "turn" in reason and unit == base.turn_unit:
                        continue  # the checkpoint turns by the other unit
                    notes.append(f"agent {name!r} is not available here ({reason})")
                    break
                if name in AGENT_NOTES:
                    notes.append(f"using {name!r}: {AGENT_NOTES[name]}")
                return cfg, notes
    finally:
        if env is not None:
            env.close()
    raise ConfigError("no agent could be built: " + "; ".join(notes))


def choose_decorruptors(base: EvalConfig, forced: str | None) -> tuple[list[str], list[str]]:
    from evaluation.harness.components import decorruptor_available

    names = [n.strip() for n in forced.split(",")] if forced else list(DEMO_DECORRUPTORS)
    chosen, notes = [], []
    for name in names:
        if name == UNWRAPPED:
            continue
        ok, why = decorruptor_available(name, base)
        if ok:
            chosen.append(name)
        else:
            notes.append(f"decorruptor {name!r} is not available, skipped ({why.splitlines()[0]})")
    if "flowdec" not in chosen and not forced:
        notes.append(
            "FlowDec's trained weights are missing: this demo compares the classical "
            "baseline(s) only; train them (flowdec train-codec / train-flow / centroids) "
            "or put a checkpoint in flowdec/pretrained/"
        )
    return chosen, notes


def demo_config(args: argparse.Namespace) -> tuple[EvalConfig, list[str]]:
    corruptions = tuple(c.strip() for c in args.corruptions.split(",") if c.strip())
    base = EvalConfig(
        agent="oracle-text",
        decorruptors=(UNWRAPPED,),
        corruptions=corruptions,
        severities=(3,),
        split=DEMO_SPLIT,
        num_episodes=args.episodes,
        clean_num_episodes=args.episodes,
        frame_size=args.frame_size,
        max_steps=args.max_steps,
        env=DEMO_ENV,
        episode_source=DEMO_EPISODE_SOURCE,
        torch_threads=max(1, (os.cpu_count() or 1) // max(1, args.workers)),
        warp_episodes=DEMO_WARP_EPISODES,
        decorruptor_kwargs=demo_decorruptor_kwargs(),
    )
    cfg, notes = choose_agent(base, args.agent)
    decs, more = choose_decorruptors(cfg, args.decorruptors)
    return cfg.replace(decorruptors=(UNWRAPPED, *decs)), notes + more


def run_dir_for(parent: Path, config: EvalConfig) -> Path:
    """One folder per demo configuration and set of checkpoints, so a rerun resumes and a new
    fallback (or retrained weights) starts afresh."""
    from evaluation.harness.manifest import checkpoint_hashes

    key = {"config": config.to_dict(), "checkpoints": checkpoint_hashes()}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
    return parent / f"{config.agent}-{digest[:8]}"


def run(args: argparse.Namespace) -> int:
    from evaluation.harness.estimate import estimate_run
    from evaluation.harness.report import (
        headline_table,
        load_fidelity_data,
        load_report_data,
        table_clean,
        table_latency,
        table_methods,
        write_report,
    )
    from evaluation.harness.runner import RunContext
    from evaluation.harness.shard import run_eval
    from evaluation.harness.units import plan_units

    start = time.perf_counter()
    try:
        say("checking what this checkout has (agent checkpoint, FlowDec weights) ...")
        _set_threads(max(1, (os.cpu_count() or 1) // max(1, args.workers)))
        config, notes = demo_config(args)
        for note in notes:
            say("NOTE: " + note)
        out = run_dir_for(Path(args.out), config)
        episodes_n = config.num_episodes
        say(
            f"agent {config.agent!r}; arms: {', '.join(config.decorruptors)}; corruptions: "
            f"{', '.join(config.corruptions)} (severity 3); {episodes_n} {config.split} episodes, "
            f"{config.frame_size} px, step cap {config.max_steps}; {args.workers} worker(s)."
        )
        if "flowdec" in config.decorruptors:
            backend = config.decorruptor_kwargs.get("flowdec", {}).get("backend", "torch")
            say(f"FlowDec runs on the {backend!r} backend.")
        ctx = RunContext(config)
        try:
            ctx.setup()
            units = plan_units(config, ctx.episodes)
            say(estimate_run(config, units, ctx, workers=args.workers).describe())
            summary = run_eval(
                config, out, workers=args.workers, progress=not args.no_progress, context=ctx
            )
        finally:
            ctx.close()
        fidelity = replay(config, out, args, notes)
        report = write_report(out)
        data = load_report_data(out)
        fid = load_fidelity_data(out) if fidelity else None
    except FlowDecError as err:
        print(f"flowdec demo: error: {err}", file=sys.stderr)
        return 2
    print()
    if fid is not None:
        n = fid.stats.panel("agreement").common([fid.baseline], fid.corrupted).sum()
        print(
            f"Paired decision fidelity (% of steps on which the agent decides as on clean "
            f"frames; every arm replayed along the clean trajectory, {n} episodes x "
            f"{args.fidelity_steps} steps, 95% intervals):"
        )
        print(table_methods(fid, [("agreement", "Decision fidelity")]))
        print()
        print("Restoration PSNR (dB) of those same frames against the clean ones:")
        print(table_methods(fid, [("psnr", "PSNR")]))
        print()
    print(
        f"Success rate and SPL (%, closed loop, {config.num_episodes} episodes per condition: "
        "too few to separate methods):"
    )
    print(headline_table(out))
    print()
    print("Clean frames:")
    print(table_clean(data))
    print()
    print("Latency per frame:")
    print(table_latency(data))
    print()
    for note in notes:
        say("NOTE: " + note)
    say(f"significance: {significance(data, fid)}")
    say(
        f"{summary.ran} episode(s) run, {summary.skipped} reused, in "
        f"{time.perf_counter() - start:.0f} s. Full report: {report}"
    )
    return 0


def replay(config: EvalConfig, out: Path, args: argparse.Namespace, notes: list[str]) -> bool:
    """The decision-fidelity replay into ``out/fidelity`` (False, with a note, when the agent
    has no decision probe or it is switched off)."""
    from evaluation.harness.fidelity import FidelityError, FidelityOptions, run_fidelity

    if args.fidelity_episodes <= 0:
        return False
    n = args.fidelity_episodes
    cfg = config.replace(num_episodes=n, clean_num_episodes=n)
    say(f"decision-fidelity replay: {n} episodes x {args.fidelity_steps} steps per arm ...")
    try:
        summary = run_fidelity(
            cfg,
            out,
            FidelityOptions(max_steps=args.fidelity_steps),
            workers=args.workers,
            progress=not args.no_progress,
        )
    except FidelityError as err:
        notes.append(f"no decision-fidelity replay: {str(err).splitlines()[0]}")
        return False
    say(f"replayed {summary.ran} (arm, episode) pair(s) in {summary.seconds:.0f} s")
    return True


def significance(data, fid) -> str:
    """One line: which differences from the unwrapped agent are significant (paired 95%
    interval excluding zero and a sign-flip p < 0.05, or Holm-adjusted p < 0.05 for one
    corruption) and which are not, for decision fidelity, PSNR and SR."""
    yes, no = [], []
    for d, metrics in ((fid, ("agreement", "psnr")), (data, ("success",))):
        if d is None:
            continue
        keep = {n for m, n in d.stats.metrics if m in metrics}
        found_yes, found_no = d.stats.findings
        yes += [t for n, t in found_yes if n in keep]
        no += [t for n, t in found_no if n in keep]
    return (
        "significant: "
        + ("; ".join(yes) if yes else "nothing")
        + ". Not significant: "
        + ("; ".join(no) if no else "nothing")
        + "."
    )


def _set_threads(n: int) -> None:
    import torch

    torch.set_num_threads(n)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="flowdec demo", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
