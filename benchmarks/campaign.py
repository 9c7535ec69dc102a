"""Follow a long ``flowdec train-flow`` run: keep checkpoints, score each with the quality script.

A training campaign on a CPU runs for hours in the background (``--resume`` continues it where it
stopped; ``--init`` restarts it from the shipped weights if its folder is lost). This script runs
beside it. Every time the run's exported model (its output folder, rewritten at each checkpoint)
has advanced by ``--every`` steps, it

1. copies the model (without ``train_state``) to ``RUN/kept/step-NNNNNN``;
2. runs ``benchmarks/quality.py`` on it (same pairs, corruption draws and start noise every time)
   and stores the JSON beside the copy;
3. appends a line to ``RUN/kept/scores.jsonl``: the mean FlowDec PSNR over the corruptions (the
   *score*), clean PSNR against the codec's, and whether the clean target (within 1 dB of the
   codec) holds.

``--baseline DIR`` scores that model (e.g. the shipped one) once on the same pairs, so every line
says whether the checkpoint is better: a higher score with the clean target held. Shipping stays
a deliberate step (copy the best kept folder into ``flowdec/pretrained`` and commit it with its
figures). ``--once`` scores the current export and exits. Example::

    .venv/bin/python benchmarks/campaign.py --run ~/flowdec-runs/fa1/model --every 1000 \\
        --baseline flowdec/pretrained/flowdec-miniworld-128 --pairs 32
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

QUALITY = Path(__file__).resolve().parent / "quality.py"


def exported_step(run: Path) -> int | None:
    """The training step of the model exported in ``run`` (None before the first export)."""
    config = run / "flowdec_config.json"
    if not config.is_file():
        return None
    try:
        meta = json.loads(config.read_text())
    except (OSError, json.JSONDecodeError):  # being rewritten: try again later
        return None
    return meta.get("extra", {}).get("training", {}).get("steps")


def keep(run: Path, step: int) -> Path:
    """Copy the exported model to ``run/kept/step-NNNNNN`` (no train state)."""
    dest = run / "kept" / f"step-{step:06d}"
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(run, dest, ignore=shutil.ignore_patterns("train_state", "kept"))
    return dest


def score(model: Path, out_json: Path, quality_args: list[str]) -> dict:
    """Run the quality script on ``model``; the summary line of its JSON."""
    cmd = [sys.executable, str(QUALITY), "--model", str(model), "--json", str(out_json)]
    subprocess.run(cmd + quality_args, check=True, stdout=subprocess.DEVNULL)
    result = json.loads(out_json.read_text())
    table = result["table"]
    corruptions = [c for c in table if c != "clean"]
    return {
        "model": str(model),
        "score": round(sum(table[c]["flowdec"] for c in corruptions) / len(corruptions), 3),
        "clean": table["clean"]["flowdec"],
        "codec_clean": table["clean"]["codec"],
        "clean_target": table["clean"]["flowdec"] >= table["clean"]["codec"] - 1.0,
        "per_corruption": {c: table[c]["flowdec"] for c in corruptions},
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="the train-flow --out folder")
    p.add_argument("--every", type=int, default=1000, help="steps between kept checkpoints")
    p.add_argument("--baseline", default=None, help="model folder every checkpoint is compared to")
    p.add_argument("--pairs", type=int, default=32)
    p.add_argument("--steps", type=int, default=3, help="Euler steps of the evaluation")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--quality-arg",
        action="append",
        default=[],
        metavar="ARG",
        help="passed on to quality.py for every model, baseline included (repeat; e.g. "
        "--quality-arg=--noise-scale=0.75 --quality-arg=--backend=onnxruntime)",
    )
    p.add_argument("--poll-s", type=float, default=60.0)
    p.add_argument("--once", action="store_true", help="score the current export and exit")
    args = p.parse_args(argv)
    run = Path(args.run).expanduser()
    kept = run / "kept"
    kept.mkdir(parents=True, exist_ok=True)
    quality_args = [
        "--pairs",
        str(args.pairs),
        "--steps",
        str(args.steps),
        "--threads",
        str(args.threads),
        "--nlm-h",
        "10",
        "--bootstrap",
        "200",
        *args.quality_arg,
    ]
    base = None
    if args.baseline:
        base_json = kept / "baseline.json"
        base = score(Path(args.baseline), base_json, quality_args)
        print(f"baseline {args.baseline}: score {base['score']} clean {base['clean']}", flush=True)
    scored = {json.loads(line)["step"] for line in _lines(kept / "scores.jsonl")}
    while True:
        step = exported_step(run)
        due = step is not None and step not in scored
        due = due and (args.once or not scored or step - max(scored) >= args.every)
        if due:
            dest = keep(run, step)
            line = {"step": step, "time": time.strftime("%Y-%m-%d %H:%M:%S")}
            try:
                line.update(score(dest, dest / "quality.json", quality_args))
            except (subprocess.CalledProcessError, OSError, KeyError) as err:
                # copied while the trainer rewrote its export: copy and score it again later
                print(f"step {step}: not scored ({err}); retrying", file=sys.stderr, flush=True)
                shutil.rmtree(dest, ignore_errors=True)
                time.sleep(args.poll_s)
                continue
            if base is not None:
                line["baseline_score"] = base["score"]
                line["better"] = line["clean_target"] and line["score"] > base["score"]
            with (kept / "scores.jsonl").open("a") as f:
                f.write(json.dumps(line) + "\n")
            scored.add(step)
            print(json.dumps(line), flush=True)
        if args.once:
            return 0
        time.sleep(args.poll_s)


def _lines(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.strip()] if path.is_file() else []


if __name__ == "__main__":
    raise SystemExit(main())
