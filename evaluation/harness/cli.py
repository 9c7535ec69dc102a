"""``flowdec eval``: agent x decorruptors x corruptions x severities x episodes, then the report.

Examples::

    flowdec eval --smoke                                   # a minute: is everything wired?
    flowdec eval --agent lm-agent --decorruptors none,flowdec,nlm --corruptions destructive \\
        --episodes 50 --clean-episodes 100 --workers 2 --out runs/val_unseen
    flowdec eval --out runs/val_unseen                     # resume the same run after a stop
    flowdec eval --report-only --out runs/val_unseen       # re-render the report
    flowdec eval --repair --out runs/val_unseen            # one record per episode again

A run holds a lock on ``--out`` while it writes it: a second run into the same folder is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from evaluation.harness.config import CLEAN, DESTRUCTIVE_SIX, SPLITS, EvalConfig, smoke_config
from flowdec.errors import ConfigError, FlowDecError

DEFAULT_OUT = "runs/eval"


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def parse_corruptions(text: str) -> tuple[str, ...]:
    """Comma list; ``destructive`` = clean + the paper's six; ``all`` = clean + every
    registered corruption."""
    out: list[str] = []
    for item in _csv(text):
        if item == "destructive":
            out += [CLEAN, *DESTRUCTIVE_SIX]
        elif item == "all":
            from evaluation.corruptions import corruption_names

            out += [CLEAN, *corruption_names()]
        else:
            out.append(item)
    return tuple(dict.fromkeys(out))


def parse_kv(items: list[str] | None, what: str) -> dict[str, Any]:
    """``KEY=VALUE`` pairs; values are read as JSON when they parse, else kept as strings."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"{what} must be KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from flowdec.argtypes import (
        device,
        existing_file,
        int_csv,
        nonnegative_int,
        positive_float,
        positive_int,
    )

    d = EvalConfig()
    parser.add_argument(
        "--config", type=existing_file, help="an EvalConfig JSON file (flags below override it)"
    )
    parser.add_argument("--agent", help=f"registered agent or pkg.mod:factory (default {d.agent})")
    parser.add_argument(
        "--agent-arg",
        action="append",
        metavar="KEY=VALUE",
        help="keyword for the agent factory, e.g. checkpoint=path (repeatable)",
    )
    parser.add_argument(
        "--decorruptors",
        help=f"comma list; 'none' is the unwrapped agent (default {','.join(d.decorruptors)})",
    )
    parser.add_argument(
        "--decorruptor-arg",
        action="append",
        metavar="NAME.KEY=VALUE",
        help="keyword for one decorruptor, e.g. flowdec.path=ckpt (repeatable)",
    )
    parser.add_argument(
        "--corruptions",
        help="comma list, 'destructive' or 'all' (default: clean + the paper's six)",
    )
    parser.add_argument("--severities", type=int_csv(1, 5), help="comma list of 1-5 (default 3)")
    parser.add_argument("--split", choices=SPLITS)
    parser.add_argument(
        "--episodes", type=positive_int, help=f"episodes per corrupted arm ({d.num_episodes})"
    )
    parser.add_argument(
        "--clean-episodes",
        type=positive_int,
        help=f"episodes of the clean arm ({d.clean_num_episodes})",
    )
    parser.add_argument(
        "--episodes-file", type=existing_file, help="a VLN-CE episode file instead of the split"
    )
    parser.add_argument("--seeds", type=int_csv(0), help="comma list of base seeds (default 0)")
    parser.add_argument("--frame-size", type=positive_int, help=f"frame side ({d.frame_size})")
    parser.add_argument("--turn-unit", type=int, choices=(15, 30), help=f"({d.turn_unit})")
    parser.add_argument("--max-steps", type=positive_int, help="step cap per episode")
    parser.add_argument(
        "--success-distance", type=positive_float, help=f"metres ({d.success_distance})"
    )
    parser.add_argument(
        "--time-varying",
        metavar="CORRUPTION@STEP",
        help="switch to CORRUPTION at frame STEP in every corrupted episode",
    )
    parser.add_argument("--no-warp", action="store_true", help="skip the warp error")
    parser.add_argument(
        "--warp-episodes",
        type=nonnegative_int,
        help="warp error on the first N episodes of each arm only",
    )
    parser.add_argument(
        "--device", type=device, help="cpu or cuda[:N] for every learned decorruptor"
    )
    parser.add_argument("--workers", type=positive_int, default=1, help="worker processes")
    parser.add_argument("--threads", type=positive_int, help="torch CPU threads per worker")
    parser.add_argument(
        "--ray",
        action="store_true",
        help="fan the work out over Ray (pip install 'flowdec-vln[ray]')",
    )
    parser.add_argument("--out", default=DEFAULT_OUT, help="run folder")
    parser.add_argument(
        "--smoke", action="store_true", help="2 episodes, 1 corruption, 64 px frames, 40-step cap"
    )
    parser.add_argument("--no-estimate", action="store_true", help="skip the time estimate")
    parser.add_argument("--estimate-only", action="store_true", help="print the estimate, stop")
    parser.add_argument("--report-only", action="store_true", help="only write the report")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out with the config of its manifest",
    )
    parser.add_argument(
        "--allow-code-change",
        action="store_true",
        help="resume a run that another code version started (recorded in its manifest)",
    )
    parser.add_argument(
        "--repair",
        action="store_true",
        help="keep one record per episode in --out, moving duplicates to duplicates/ (no loss)",
    )
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--measure",
        default="closed-loop",
        help="comma list: closed-loop (episodes scored as VLN-CE scores) and/or fidelity (the "
        "paired decision-fidelity replay along the clean agent's trajectory, into OUT/fidelity; "
        "evaluation.harness.fidelity)",
    )
    parser.add_argument(
        "--fidelity-steps",
        type=int,
        help="replay at most the first N steps of each clean trajectory (default: all)",
    )
    parser.add_argument(
        "--batch-streams",
        type=positive_int,
        default=1,
        metavar="K",
        help="fidelity replay: clean up to K units of one batching decorruptor arm (FlowDec, "
        "Dec-DPM) together, one batched call per step, e.g. the corruptions of one episode; the "
        "records are the same within one uint8 level (default 1: one unit at a time). Recorded "
        "per invocation in OUT/fidelity/manifest.json; a resume may use another K. The "
        "closed loop runs one unit at a time whatever K",
    )
    parser.add_argument(
        "--list",
        action="store_true",
        help="list the registered agents, decorruptors and corruptions",
    )


def list_registered() -> str:
    """Registered agents, decorruptors and corruptions, one line each."""
    from evaluation.corruptions import corruption_names
    from evaluation.harness.agents import AGENTS
    from evaluation.harness.components import load_builtin_decorruptors

    return "\n".join(
        [
            "agents:       " + ", ".join(AGENTS.names()) + "  (or pkg.module:factory)",
            "decorruptors: none (unwrapped), "
            + ", ".join(load_builtin_decorruptors())
            + "  (or pkg.module:Class)",
            "corruptions:  clean, " + ", ".join(corruption_names()) + "  (or destructive, all)",
        ]
    )


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The EvalConfig the flags describe (a --config file first, then the flags on top)."""
    changes: dict[str, Any] = {}
    if args.agent:
        changes["agent"] = args.agent
    if args.agent_arg:
        changes["agent_kwargs"] = parse_kv(args.agent_arg, "--agent-arg")
    if args.decorruptors:
        changes["decorruptors"] = tuple(_csv(args.decorruptors))
    if args.decorruptor_arg:
        per: dict[str, dict[str, Any]] = {}
        for item in args.decorruptor_arg:
            name, sep, rest = item.partition(".")
            if not sep:
                raise ConfigError(f"--decorruptor-arg must be NAME.KEY=VALUE, got {item!r}")
            per.setdefault(name, {}).update(parse_kv([rest], "--decorruptor-arg"))
        changes["decorruptor_kwargs"] = per
    if args.corruptions:
        changes["corruptions"] = parse_corruptions(args.corruptions)
    if args.severities:
        changes["severities"] = tuple(int(s) for s in _csv(args.severities))
    if args.seeds:
        changes["seeds"] = tuple(int(s) for s in _csv(args.seeds))
    for flag, key in (
        ("split", "split"),
        ("episodes", "num_episodes"),
        ("clean_episodes", "clean_num_episodes"),
        ("episodes_file", "episodes_file"),
        ("frame_size", "frame_size"),
        ("turn_unit", "turn_unit"),
        ("max_steps", "max_steps"),
        ("success_distance", "success_distance"),
        ("device", "device"),
        ("threads", "torch_threads"),
        ("warp_episodes", "warp_episodes"),
    ):
        if getattr(args, flag) is not None:
            changes[key] = getattr(args, flag)
    if args.time_varying:
        name, sep, step = args.time_varying.partition("@")
        if not sep:
            raise ConfigError(f"--time-varying must be CORRUPTION@STEP, got {args.time_varying!r}")
        changes.update(time_varying=True, time_varying_to=name, switch_step=int(step))
    if args.no_warp:
        changes["warp_error"] = False
    base = EvalConfig.load(args.config) if args.config else EvalConfig()
    config = base.replace(**changes)
    return smoke_config(config) if args.smoke else config


def run(args: argparse.Namespace) -> int:
    from evaluation.harness.report import (
        headline_table,
        load_report_data,
        table_clean,
        write_report,
    )

    out = Path(args.out)
    try:
        if args.list:
            print(list_registered())
            return 0
        if args.repair:
            from evaluation.harness.results import repair_results

            print(f"flowdec eval: {repair_results(out).describe()}")
            return 0
        if args.report_only:
            report = write_report(out)
            print(headline_table(out))
            print(f"\nReport: {report}")
            return 0
        measures = set(_csv(args.measure))
        if not measures or measures - {"closed-loop", "fidelity"}:
            raise ConfigError(f"--measure takes closed-loop and/or fidelity, got {args.measure!r}")
        if args.resume:
            from evaluation.harness.manifest import read_manifest

            where = out if (out / "manifest.json").is_file() or "closed-loop" in measures else None
            config = EvalConfig.from_dict(read_manifest(where or out / "fidelity")["config"])
        else:
            config = config_from_args(args)
        if "fidelity" in measures:
            replay_fidelity(config, out, args)
        if "closed-loop" not in measures:
            report = write_report(out)
            print(f"\nReport: {report}")
            return 0
        summary = evaluate(config, out, args)
        if summary is None:
            return 0
        report = write_report(out)
        data = load_report_data(out)
        print(headline_table(out))
        print()
        print(table_clean(data))
        print(
            f"\nRan {summary.ran} episode(s) ({summary.skipped} already done) in "
            f"{summary.seconds:.0f} s. Report: {report}"
        )
        return 0
    except FlowDecError as err:
        print(f"flowdec eval: error: {err}", file=sys.stderr)
        return 2


def replay_fidelity(config: EvalConfig, out: Path, args: argparse.Namespace) -> Any:
    """The decision-fidelity replay of ``config`` into ``out/fidelity`` (resumable)."""
    from evaluation.harness.fidelity import FidelityOptions, fidelity_dir, run_fidelity
    from evaluation.harness.manifest import read_manifest

    steps = args.fidelity_steps
    if steps is None and args.resume and (fidelity_dir(out) / "manifest.json").is_file():
        steps = (read_manifest(fidelity_dir(out)).get("fidelity") or {}).get("max_steps")
    if config.torch_threads is not None:
        import torch

        torch.set_num_threads(config.torch_threads)
    summary = run_fidelity(
        config,
        out,
        FidelityOptions(max_steps=steps),
        workers=args.workers,
        progress=not args.no_progress,
        batch_streams=args.batch_streams,
    )
    print(
        f"flowdec eval: fidelity replay of {summary.ran} (arm, episode) pair(s) "
        f"({summary.skipped} already done) in {summary.seconds:.0f} s."
    )
    return summary


def evaluate(config: EvalConfig, out: Path, args: argparse.Namespace) -> Any:
    """Estimate, then run (resuming) into ``out``; None when only the estimate was asked for."""
    from evaluation.harness.results import run_lock

    with run_lock(out):  # refused at once, before the estimate, when another run writes `out`
        return _evaluate(config, out, args)


def _evaluate(config: EvalConfig, out: Path, args: argparse.Namespace) -> Any:
    from evaluation.harness.estimate import estimate_run
    from evaluation.harness.results import ResultStore
    from evaluation.harness.runner import RunContext
    from evaluation.harness.shard import run_eval
    from evaluation.harness.units import arms, plan_units

    if config.torch_threads is not None:
        import torch

        torch.set_num_threads(config.torch_threads)
    ctx = RunContext(config).setup()
    units = plan_units(config, ctx.episodes)
    done = ResultStore(out).finished_keys()
    todo = [u for u in units if u.key not in done]
    print(
        f"flowdec eval: {len(units)} planned episode(s) over {len(arms(config))} arm(s) and "
        f"{len(ctx.episodes)} episode(s); {len(units) - len(todo)} already done in {out}."
    )
    if todo and not args.no_estimate:
        est = estimate_run(config, todo, ctx, workers=args.workers)
        print("flowdec eval: " + est.describe(), flush=True)
    if args.estimate_only:
        ctx.close()
        return None
    try:
        return run_eval(
            config,
            out,
            workers=args.workers,
            use_ray=args.ray,
            progress=not args.no_progress,
            context=ctx if args.workers <= 1 and not args.ray else None,
            allow_code_change=args.allow_code_change,
        )
    finally:
        ctx.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m evaluation.harness.cli ...`` (the same as ``flowdec eval ...``)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    parser = argparse.ArgumentParser(prog="flowdec eval", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
