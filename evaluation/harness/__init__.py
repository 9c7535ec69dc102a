"""The benchmark harness: wrapped vs unwrapped agents under corruption, scored as VLN-CE scores.

Python API::

    from evaluation.harness import EvalConfig, run_eval, write_report

    config = EvalConfig(agent="lm-agent", decorruptors=("none", "flowdec", "nlm"),
                        corruptions=("clean", "fog", "gaussian_noise"), num_episodes=50)
    run_eval(config, "runs/my-run", workers=2)      # resumable; JSONL per finished episode
    print(write_report("runs/my-run"))               # runs/my-run/report/report.md + PNGs

Agents and decorruptors are registered names (:data:`AGENTS`,
``flowdec.decorruptor.DECORRUPTORS``) or import paths ``package.module:attr``. The command line is
``flowdec eval`` (:mod:`evaluation.harness.cli`).
"""

from evaluation.harness.agents import AGENTS, build_agent
from evaluation.harness.aggregate import (
    ArmSummary,
    Estimate,
    aggregate,
    check_records,
    load_run,
    recovery_ratio,
)
from evaluation.harness.config import CLEAN, DESTRUCTIVE_SIX, UNWRAPPED, EvalConfig, smoke_config
from evaluation.harness.report import write_report
from evaluation.harness.results import ResultsError, ResultStore
from evaluation.harness.runner import RunContext, run_unit
from evaluation.harness.shard import RunSummary, run_eval, shard_units
from evaluation.harness.units import Arm, Unit, plan_units

__all__ = [
    "AGENTS",
    "CLEAN",
    "DESTRUCTIVE_SIX",
    "UNWRAPPED",
    "Arm",
    "ArmSummary",
    "Estimate",
    "EvalConfig",
    "ResultStore",
    "ResultsError",
    "RunContext",
    "RunSummary",
    "Unit",
    "aggregate",
    "build_agent",
    "check_records",
    "load_run",
    "plan_units",
    "recovery_ratio",
    "run_eval",
    "run_unit",
    "shard_units",
    "smoke_config",
    "write_report",
]
