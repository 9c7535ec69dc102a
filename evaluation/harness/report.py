"""The run report: Markdown tables in the paper's shapes and PNG figures, in one folder.

Tables: per-corruption SR and SPL of the unwrapped agent (paper table 1); methods x corruptions
with averages and the recovery ratio (SR_dec - SR_cor) / (SR_clean - SR_cor) (table 2); warp error
(table 3); latency and peak memory per frame, decorruptor and agent apart, with ratios (table 4);
the clean-condition cost (table 5); unparsable agent outputs per arm. Figures: corrupted ->
decorrupted frame strips along one episode, per-corruption SR bars per method, and a top-down
trajectory plot of wrapped against unwrapped agents on one episode.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.harness.aggregate import ArmSummary, Condition, Estimate, aggregate
from evaluation.harness.config import CLEAN, UNWRAPPED
from evaluation.harness.fidelity import FIDELITY_METRICS, has_fidelity, load_fidelity
from evaluation.harness.manifest import read_manifest
from evaluation.harness.report_stats import (
    CLOSED_LOOP_METRICS,
    RECOVERY_METRICS,
    PairedStats,
    clean_condition,
    fmt_interval,
    fmt_p,
    fmt_signed,
    scale_of,
)
from evaluation.harness.results import ResultsError, ResultStore
from evaluation.stats import Interval

#: Short column names as in the paper's tables.
SHORT = {
    "gaussian_noise": "Gauss.",
    "shot_noise": "Shot",
    "impulse_noise": "Impul.",
    "defocus_blur": "Defoc.",
    "motion_blur": "Motion",
    "zoom_blur": "Zoom",
    "snow": "Snow",
    "fog": "Fog",
    "light_out": "Lightout",
    "pixelate": "Pixel.",
    "jpeg_compression": "JPEG",
    "contrast": "Cont.",
    "brightness": "Bright.",
    CLEAN: "Clean",
}
METHOD_NAMES = {UNWRAPPED: "unwrapped", "identity": "identity (adapter)"}
#: Frames per row of a strip figure (evenly spaced along the saved episode).
STRIP_COLUMNS = 6
#: The method the latency ratios divide by, first one present.
REFERENCE_METHODS = ("flowdec", "flowdec-c1")


def _code_line(manifest: dict) -> str:
    """The header's code line: the run's commit, then those of any resumption under
    ``--allow-code-change``."""

    def name(code: dict) -> str:
        return (code.get("commit") or "unknown") + (
            " (uncommitted changes)" if code.get("dirty") else ""
        )

    first = name(manifest.get("code", {}))
    later = []
    for inv in manifest.get("invocations", []):
        c = name(inv.get("code", {}))
        if inv.get("allow_code_change") and c != first and c not in later:
            later.append(c)
    if not later:
        return f"code {first}"
    return f"code {first}, resumed with code {', '.join(later)} (`--allow-code-change`)"


def method_label(name: str) -> str:
    return METHOD_NAMES.get(name, name)


def cond_label(corruption: str, severity: int, multi_severity: bool) -> str:
    base = SHORT.get(corruption, corruption)
    return f"{base}@{severity}" if multi_severity and corruption != CLEAN else base


def fmt_pct(e: Estimate | None, ci: bool = True) -> str:
    """ "13.7 [8.0, 20.3]" (%, the estimate's own interval), or without the interval."""
    if e is None:
        return "—"
    text = f"{100 * e.mean:.1f}"
    if ci and math.isfinite(e.low) and math.isfinite(e.high):
        text += f" [{100 * e.low:.1f}, {100 * e.high:.1f}]"
    return text


def fmt_num(x: float | None, digits: int = 3) -> str:
    return "—" if x is None or not math.isfinite(x) else f"{x:.{digits}f}"


def fmt_est(e: Estimate | Interval | None, digits: int = 3) -> str:
    """ "0.075 [0.061, 0.090]": the mean and its (bounded) interval, unscaled."""
    if e is None:
        return "—"
    mean = e.mean if isinstance(e, Estimate) else e.estimate
    if math.isfinite(e.low) and math.isfinite(e.high):
        return f"{mean:.{digits}f} [{e.low:.{digits}f}, {e.high:.{digits}f}]"
    return f"{mean:.{digits}f}"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


@dataclass
class ReportData:
    """Summaries of one run, organised for the tables."""

    summaries: dict[Condition, ArmSummary]
    records: list[dict[str, Any]]
    manifest: dict[str, Any]
    metric_set: tuple[tuple[str, str], ...] = CLOSED_LOOP_METRICS

    def __post_init__(self) -> None:
        self.agent = next(iter(self.summaries))[0] if self.summaries else "?"
        decs = self.manifest.get("config", {}).get("decorruptors") or sorted(
            {c[1] for c in self.summaries}
        )
        self.methods = [d for d in decs if any(c[1] == d for c in self.summaries)]
        conds = []
        for c in self.summaries:
            if (c[2], c[3]) not in conds:
                conds.append((c[2], c[3]))
        order = self.manifest.get("config", {}).get("corruptions") or []
        conds.sort(key=lambda cs: (order.index(cs[0]) if cs[0] in order else 99, cs[1]))
        self.conditions = conds
        self.corrupted = [cs for cs in conds if cs[0] != CLEAN]
        self.multi_severity = len({s for _, s in self.corrupted}) > 1
        self.baseline = next((m for m in (UNWRAPPED, "identity") if m in self.methods), None)

    def get(self, method: str, corruption: str, severity: int) -> ArmSummary | None:
        return self.summaries.get((self.agent, method, corruption, severity))

    def label(self, cs: tuple[str, int]) -> str:
        return cond_label(cs[0], cs[1], self.multi_severity)

    @property
    def clean(self) -> tuple[str, int] | None:
        return clean_condition(self.conditions)

    @cached_property
    def stats(self) -> PairedStats:
        """Paired statistics of the closed-loop records (:mod:`.report_stats`)."""
        return PairedStats(
            self.records,
            self.methods,
            self.baseline,
            self.corrupted,
            self.clean,
            metrics=self.metric_set,
        )

    def _records(self, method: str, cs: tuple[str, int]) -> list[dict[str, Any]]:
        return [
            r
            for r in self.records
            if r["decorruptor"] == method and r["corruption"] == cs[0] and r["severity"] == cs[1]
        ]


def load_report_data(run_dir: str | Path) -> ReportData:
    """Check and aggregate the run folder's results against its manifest."""
    manifest = read_manifest(run_dir)
    records = ResultStore(run_dir).records()
    summaries = aggregate(records, [tuple(k) for k in manifest["units"]])
    return ReportData(summaries, records, manifest)


# ---------------------------------------------------------------------------------------------
# tables


def table_unwrapped(data: ReportData) -> str:
    """Paper table 1: SR and SPL (%) of the unwrapped agent per condition."""
    if data.baseline is None:
        return "_No unwrapped arm in this run._"
    header = ["Metric", *[data.label(cs) for cs in data.conditions]]
    rows = []
    for metric, name in (("success", "SR"), ("spl", "SPL")):
        cells = []
        for cs in data.conditions:
            s = data.get(data.baseline, *cs)
            cells.append(fmt_pct(s.metrics.get(metric) if s else None))
        rows.append([name, *cells])
    return md_table(header, rows)


def table_methods(data: ReportData, metrics: Sequence[tuple[str, str]] | None = None) -> str:
    """Paper table 2 with paired statistics: per method and corruption the mean (%), then the
    average over corruptions with its episode-clustered interval, the paired difference from the
    unwrapped agent, and (SR) the recovery ratio on matched episodes, each with its interval."""
    if not data.corrupted:
        return "_No corrupted condition in this run._"
    st = data.stats
    metrics = [m for m in (metrics or data.metric_set) if m in st.metrics]
    header = [
        "Method",
        "Metric",
        *[data.label(cs) for cs in data.corrupted],
        "Avg. [95% CI]",
        "Δ vs unwrapped [95% CI]",
        "Recovery [95% CI]",
    ]
    rows = []
    for metric, name in metrics:
        sc, dg = scale_of(metric)
        for method in data.methods:
            cells = []
            for cs in data.corrupted:
                s = data.get(method, *cs)
                e = s.metrics.get(metric) if s else None
                cells.append("—" if e is None else f"{sc * e.mean:.{dg}f}")
            rec = "—"
            if metric in RECOVERY_METRICS and method != data.baseline:
                r = st.recovery(method, metric)
                rec = fmt_interval(r, scale=1.0, digits=2) if r else "—"
            rows.append(
                [
                    method_label(method),
                    name,
                    *cells,
                    fmt_interval(st.average(metric, method), sc, dg),
                    fmt_signed(
                        st.difference(metric, method), sc, dg, bold=st.supported(metric, method)
                    )
                    if method != data.baseline
                    else "—",
                    rec,
                ]
            )
    return md_table(header, rows)


def table_recovery(data: ReportData) -> str:
    """Recovery ratio per corruption and of the average, per wrapped method, on matched episodes
    (the unwrapped agent's clean SR of the same episodes), with bootstrap intervals; "n/a"
    where the corruption took no success rate away on those episodes."""
    st = data.stats
    if data.baseline is None or data.clean is None or not data.corrupted:
        return "_Needs the unwrapped arm on clean and corrupted frames._"
    header = ["Method", *[data.label(cs) for cs in data.corrupted], "Avg."]
    rows = []
    for method in st.compared:
        cells = []
        for cs in data.corrupted:
            r = st.condition_recovery(method, cs)
            gap = _gap(data, cs)
            cells.append("n/a" if r is None or gap <= 0 else fmt_interval(r, 1.0, 2))
        r = st.recovery(method)
        cells.append(fmt_interval(r, 1.0, 2) if r else "n/a")
        rows.append([method_label(method), *cells])
    mc = st.matched_clean()
    note = (
        f"\n\nSR_clean of the unwrapped agent on these episodes: {fmt_interval(mc)} %" if mc else ""
    )
    return md_table(header, rows) + note


def _gap(data: ReportData, cs: tuple[str, int]) -> float:
    """Unwrapped clean SR minus unwrapped SR under ``cs``, on the episodes of ``cs``."""
    p = data.stats.panel("success")
    base = data.baseline
    mask = p.common([base], [cs]) & p.common([base], [data.clean])
    if not mask.any():
        return 0.0
    vc = p.values[base][mask, p.column(data.clean)].mean()
    vs = p.values[base][mask, p.column(cs)].mean()
    return float(vc - vs)


def table_paired(data: ReportData, metric: str = "success", name: str = "SR") -> str:
    """Per corruption, each method minus the unwrapped agent (points) on the same episodes:
    wins/losses (episodes only the method / only the unwrapped agent succeeded in) and the exact
    McNemar p-value, Holm-adjusted over every method and corruption (sign-flip test for
    continuous metrics). Bold: Holm-adjusted p < 0.05."""
    tests = data.stats.condition_tests(metric)
    if not tests:
        return "_No paired comparison in this run._"
    header = ["Method", *[data.label(cs) for cs in data.corrupted]]
    rows = []
    for method in data.stats.compared:
        cells = []
        for cs in data.corrupted:
            t = tests.get((method, cs))
            if t is None:
                cells.append("—")
                continue
            text = f"{100 * t.test.difference.estimate:+.1f}"
            if t.test.wins is not None:
                text += f" ({t.test.wins}/{t.test.losses})"
            text += f" p {fmt_p(t.p_holm)}"
            cells.append(f"**{text}**" if t.supported else text)
        rows.append([method_label(method), *cells])
    return f"Δ{name} (points){' (wins/losses)' if metric == 'success' else ''}, Holm p:\n\n" + (
        md_table(header, rows)
    )


def table_warp(data: ReportData) -> str:
    """Paper table 3: mean warp error of the frames the agent saw (lower is better), per
    condition with its bootstrap interval, the average over corruptions and the paired
    difference from the unwrapped agent (episode-clustered)."""
    st = data.stats
    header = [
        "Method",
        *[data.label(cs) for cs in data.conditions],
        "Avg. (corrupted) [95% CI]",
        "Δ vs unwrapped [95% CI]",
    ]
    has_warp = any(r.get("warp_error") is not None for r in data.records)
    rows = []
    for method in data.methods:
        cells = []
        for cs in data.conditions:
            s = data.get(method, *cs)
            cells.append(fmt_num(s.warp_error.mean if s and s.warp_error else None))
        avg = diff = None
        if has_warp and data.corrupted:
            avg = st.average("warp_error", method)
            if method != data.baseline:
                diff = st.difference("warp_error", method)
        rows.append(
            [
                method_label(method),
                *cells,
                fmt_interval(avg, 1.0, 3),
                fmt_signed(diff, 1.0, 3, bold=st.supported("warp_error", method)) if diff else "—",
            ]
        )
    return md_table(header, rows)


def _method_latency(data: ReportData, method: str) -> dict[str, float | None]:
    recs = [r for r in data.records if r["decorruptor"] == method]
    dec_calls = sum(int(r.get("decorruptor_calls") or 0) for r in recs)
    agent_calls = sum(int(r.get("agent_calls") or 0) for r in recs)
    dec_total = sum(float(r.get("decorruptor_ms_total") or 0) for r in recs)
    agent_total = sum(float(r.get("agent_ms_total") or 0) for r in recs)
    medians = sorted(
        r["decorruptor_ms_median"] for r in recs if r.get("decorruptor_ms_median") is not None
    )
    dec_peaks = [r["decorruptor_peak_mb"] for r in recs if r.get("decorruptor_peak_mb") is not None]
    agent_peaks = [r["agent_peak_mb"] for r in recs if r.get("agent_peak_mb") is not None]
    filters = [r["filter"] for r in recs if r.get("filter")]
    filtered = sum(f["frames"] for f in filters)
    return {
        "c3_share": sum(f["c3_ran"] for f in filters) / filtered if filtered else None,
        "dec_ms": dec_total / dec_calls if dec_calls else None,
        "dec_median": medians[len(medians) // 2] if medians else None,
        "agent_ms": agent_total / agent_calls if agent_calls else None,
        "dec_peak": max(dec_peaks) if dec_peaks else None,
        "agent_peak": max(agent_peaks) if agent_peaks else None,
        "frames": agent_calls,
    }


def table_latency(data: ReportData) -> str:
    """Paper table 4: per-frame latency (ms) of the decorruptor on top of the agent, with the
    ratio of each method's decorruptor time to the reference method's, and peak extra memory."""
    lat = {m: _method_latency(data, m) for m in data.methods}
    ref = next((m for m in REFERENCE_METHODS if m in lat and lat[m]["dec_ms"]), None)
    header = [
        "Method",
        "Frames",
        "Agent ms/frame",
        "Decorruptor ms/frame (mean)",
        "Decorruptor ms (median)",
        "Total ms/frame",
        f"Decorruptor time / {ref}" if ref else "Ratio",
        "Decorruptor peak MiB",
        "Agent peak MiB",
        "Frames with the c3 pass",
    ]
    rows = []
    for m, v in lat.items():
        total = (v["agent_ms"] or 0) + (v["dec_ms"] or 0) if v["agent_ms"] is not None else None
        ratio = "—"
        if ref and v["dec_ms"] is not None and lat[ref]["dec_ms"]:
            ratio = f"{v['dec_ms'] / lat[ref]['dec_ms']:.2f}x"
        rows.append(
            [
                method_label(m),
                v["frames"],
                fmt_num(v["agent_ms"], 1),
                fmt_num(v["dec_ms"], 1),
                fmt_num(v["dec_median"], 1),
                fmt_num(total, 1),
                ratio,
                fmt_num(v["dec_peak"], 1),
                fmt_num(v["agent_peak"], 1),
                "—" if v["c3_share"] is None else f"{100 * v['c3_share']:.0f}%",
            ]
        )
    return md_table(header, rows)


def table_clean(data: ReportData) -> str:
    """Paper table 5: SR and SPL (%) on clean frames, and the paired change against the
    unwrapped agent on the same episodes, with the exact McNemar p (Holm over methods)."""
    if data.clean is None:
        return "_No clean condition in this run._"
    tests = data.stats.clean_tests("success")
    header = [
        "Method",
        "SR [95% CI]",
        "SPL [95% CI]",
        "ΔSR vs unwrapped [95% CI]",
        "McNemar (wins/losses), Holm p",
    ]
    rows = []
    for m in data.methods:
        s = data.get(m, *data.clean)
        if s is None:
            continue
        delta, test = "—", "—"
        t = tests.get((m, data.clean))
        if t is not None:
            delta = fmt_signed(t.test.difference, bold=False)
            test = (
                f"{t.test.wins}/{t.test.losses}, p {fmt_p(t.p_holm)}"
                if t.test.wins is not None
                else f"p {fmt_p(t.p_holm)}"
            )
            test = f"**{test}**" if t.supported else test
        rows.append(
            [method_label(m), fmt_pct(s.metrics["success"]), fmt_pct(s.metrics["spl"]), delta, test]
        )
    return md_table(header, rows)


def table_unparsable(data: ReportData) -> str:
    """Unparsable agent outputs and decorruptor failures (passed through raw) per arm."""
    header = [
        "Method",
        "Condition",
        "Episodes",
        "Agent calls",
        "Unparsable",
        "Rate",
        "Decorruptor failures",
        "Other metrics (OS / nDTW / NE m)",
    ]
    rows = []
    for m in data.methods:
        for cs in data.conditions:
            s = data.get(m, *cs)
            if s is None:
                continue
            other = " / ".join(
                [
                    fmt_pct(s.metrics.get("oracle_success"), ci=False),
                    fmt_pct(s.metrics.get("ndtw"), ci=False),
                    fmt_num(s.metrics["navigation_error"].mean, 2)
                    if "navigation_error" in s.metrics
                    else "—",
                ]
            )
            rows.append(
                [
                    method_label(m),
                    data.label(cs),
                    s.n,
                    s.agent_calls,
                    s.unparsable,
                    f"{100 * s.unparsable_rate:.1f}%",
                    s.decorruptor_failures,
                    other,
                ]
            )
    return md_table(header, rows)


# ---------------------------------------------------------------------------------------------
# figures


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_sr_bars(data: ReportData, path: Path) -> Path:
    """Grouped bars: SR (%) per condition, one bar per method, 95% CI as error bars."""
    plt = _plt()
    conds = data.conditions
    width = 0.8 / max(1, len(data.methods))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(conds) + 2), 3.6))
    x = np.arange(len(conds))
    for i, m in enumerate(data.methods):
        means, lo, hi = [], [], []
        for cs in conds:
            s = data.get(m, *cs)
            e = s.metrics["success"] if s else None
            means.append(100 * e.mean if e else np.nan)
            lo.append(100 * (e.mean - e.low) if e else 0)
            hi.append(100 * (e.high - e.mean) if e else 0)
        ax.bar(
            x + (i - (len(data.methods) - 1) / 2) * width,
            means,
            width,
            yerr=[lo, hi],
            capsize=2,
            label=method_label(m),
        )
    ax.set_xticks(x, [data.label(cs) for cs in conds], rotation=30, ha="right")
    ax.set_ylabel("SR (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"Success rate per condition ({data.agent})")
    ax.legend(fontsize=8, ncol=min(4, len(data.methods)))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure_warp_bars(data: ReportData, path: Path) -> Path | None:
    """Grouped bars: mean warp error per condition, one bar per method (95% CI error bars)."""
    if not any(s.warp_error for s in data.summaries.values()):
        return None
    plt = _plt()
    conds = data.conditions
    width = 0.8 / max(1, len(data.methods))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(conds) + 2), 3.4))
    x = np.arange(len(conds))
    for i, m in enumerate(data.methods):
        means, err = [], []
        for cs in conds:
            s = data.get(m, *cs)
            e = s.warp_error if s else None
            means.append(e.mean if e else np.nan)
            err.append(e.half_width if e and math.isfinite(e.half_width) else 0)
        ax.bar(
            x + (i - (len(data.methods) - 1) / 2) * width,
            means,
            width,
            yerr=err,
            capsize=2,
            label=method_label(m),
        )
    ax.set_xticks(x, [data.label(cs) for cs in conds], rotation=30, ha="right")
    ax.set_ylabel("warp error (lower is better)")
    ax.set_title("Temporal consistency of the frames the agent saw")
    ax.legend(fontsize=8, ncol=min(4, len(data.methods)))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _strip_records(data: ReportData, corruption: str, severity: int) -> list[dict[str, Any]]:
    out = []
    for m in data.methods:
        recs = [r for r in data._records(m, (corruption, severity)) if r.get("frames_file")]
        recs.sort(key=lambda r: (r["seed"], r["episode_index"]))
        if recs:
            out.append(recs[0])
    return out


def figure_strip(data: ReportData, run_dir: Path, cs: tuple[str, int], path: Path) -> Path | None:
    """Rows: the clean frame, then per method the corrupted frame it got and the decorrupted
    frame the agent saw, at evenly spaced steps of the saved episode."""
    recs = [r for r in _strip_records(data, *cs) if (run_dir / r["frames_file"]).is_file()]
    if not recs:
        return None  # no saved frames (or a copy of the run without its frames/ folder)
    plt = _plt()
    rows: list[tuple[str, np.ndarray]] = []
    for r in recs:
        with np.load(run_dir / r["frames_file"]) as z:
            frames = {k: z[k] for k in ("clean", "corrupted", "seen", "steps")}
        label = method_label(r["decorruptor"])
        if not rows:
            rows.append((f"clean ({label} path)", frames["clean"]))
        if r["decorruptor"] == UNWRAPPED:
            rows.append((f"{data.label(cs)} -> {label}", frames["corrupted"]))
        else:
            rows.append((f"{data.label(cs)} ({label} path)", frames["corrupted"]))
            rows.append((f"-> {label}", frames["seen"]))
    cols = min(STRIP_COLUMNS, max(len(f) for _, f in rows))
    rows = [
        (label, f[np.linspace(0, len(f) - 1, min(cols, len(f))).round().astype(int)])
        for label, f in rows
    ]
    fig, axes = plt.subplots(
        len(rows), cols, figsize=(1.3 * cols + 1.6, 1.3 * len(rows) + 0.3), squeeze=False
    )
    for i, (label, frames) in enumerate(rows):
        for j in range(cols):
            ax = axes[i][j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j < len(frames):
                ax.imshow(frames[j])
            else:
                ax.axis("off")
        axes[i][0].set_ylabel(label, fontsize=7, rotation=0, ha="right", va="center")
    fig.suptitle(
        f"Frames along episode {recs[0]['episode_id']} ({recs[0]['scene_id']})", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(path, dpi=72)
    plt.close(fig)
    return path


def _scene_walls(scene_id: str) -> list:
    """Wall segments ((x, z), (x, z)) of an embedded-world scene; [] for other scenes."""
    try:
        from evaluation.world import generate_scene

        return [tuple(map(tuple, seg)) for seg in generate_scene(scene_id).wall_segments()]
    except (ImportError, ValueError, KeyError, TypeError):
        return []


def figure_trajectories(data: ReportData, cs: tuple[str, int], path: Path) -> Path | None:
    """Top-down (x, z) paths on one episode: reference, unwrapped and each wrapped agent."""
    recs = []
    first = None
    for m in data.methods:
        rs = sorted(data._records(m, cs), key=lambda r: (r["seed"], r["episode_index"]))
        if first is None and rs:
            first = (rs[0]["scene_id"], rs[0]["episode_id"], rs[0]["seed"])
        rs = [r for r in rs if first and (r["scene_id"], r["episode_id"], r["seed"]) == first]
        recs += rs[:1]
    if not recs:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.8, 4.4))
    for a, b in _scene_walls(recs[0]["scene_id"]):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="0.6", lw=1)
    ref = np.asarray(recs[0]["reference_path"], dtype=float)
    if len(ref):
        ax.plot(ref[:, 0], ref[:, 2], "k--", lw=2, label="reference")
        ax.plot(ref[-1, 0], ref[-1, 2], "k*", ms=14, label="goal")
    for r in recs:
        p = np.asarray(r["path"], dtype=float)
        ok = "success" if r["metrics"].get("success") else "fail"
        ax.plot(p[:, 0], p[:, 2], lw=1.5, label=f"{method_label(r['decorruptor'])} ({ok})")
    ax.plot(ref[0, 0], ref[0, 2], "ko", ms=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(f"{data.label(cs)}: episode {recs[0]['episode_id']}", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------


def write_report(run_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """Write ``report.md``, ``summary.json`` and ``figures/*.png`` for the run in ``run_dir``.

    Returns the path of ``report.md``. Raises ResultsError if the results are incomplete,
    duplicated or not finite (see :mod:`evaluation.harness.aggregate`).
    """
    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "report"
    figures = out_dir / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    if not (run_dir / "manifest.json").is_file() and has_fidelity(run_dir):
        return write_fidelity_report(run_dir, out_dir)
    data = load_report_data(run_dir)
    cfg = data.manifest.get("config", {})
    fidelity = load_fidelity_data(run_dir) if has_fidelity(run_dir) else None

    figs: list[tuple[str, Path]] = []
    figs.append(("Success rate per condition", figure_sr_bars(data, figures / "sr_bars.png")))
    warp_png = figure_warp_bars(data, figures / "warp_bars.png")
    if warp_png:
        figs.append(("Warp error per condition", warp_png))
    strip_conds = data.corrupted or data.conditions
    for cs in strip_conds:
        name = f"strip_{cs[0]}_{cs[1]}.png"
        p = figure_strip(data, run_dir, cs, figures / name)
        if p is None and (figures / name).is_file():
            p = figures / name  # a re-render without the run's frames/ keeps the strip it drew
        if p:
            figs.append((f"Frames, {data.label(cs)}", p))
    traj_cs = (
        data.corrupted[0] if data.corrupted else (data.conditions[0] if data.conditions else None)
    )
    if traj_cs:
        p = figure_trajectories(data, traj_cs, figures / "trajectories.png")
        if p:
            figs.append(("Top-down trajectories, wrapped vs unwrapped", p))

    n_eps = {
        data.label(cs): (
            data.get(data.methods[0], *cs).n
            if data.methods and data.get(data.methods[0], *cs)
            else 0
        )
        for cs in data.conditions
    }
    lines = [
        f"# FlowDec benchmark report: {data.agent}",
        "",
        f"- Run folder: `{run_dir}`; {_code_line(data.manifest)}",
        f"- Agent `{data.agent}`; methods: {', '.join(method_label(m) for m in data.methods)}",
        f"- Split `{cfg.get('split')}`, frame size {cfg.get('frame_size')}, turn unit "
        f"{cfg.get('turn_unit')} deg, seeds {cfg.get('seeds')}"
        + (
            f", time-varying: switch to {cfg.get('time_varying_to')} at step "
            f"{cfg.get('switch_step')}"
            if cfg.get("time_varying")
            else ""
        ),
        f"- Episodes per condition (every method sees the same ones): {n_eps}",
        f"- Machine: {data.manifest.get('cpu_count')} CPU cores, torch threads per worker "
        f"{data.manifest.get('torch_threads')}, workers per invocation "
        f"{[i.get('workers') for i in data.manifest.get('invocations', [])]}; checkpoints: "
        + (
            ", ".join(f"`{k}` {v[:12]}" for k, v in data.manifest.get("checkpoints", {}).items())
            or "none"
        ),
        "- Intervals are 95%. One condition's SR: Wilson (one episode per row). Everything "
        "else: a percentile bootstrap over episodes (10,000 resamples, seed 0), so SPL, nDTW and "
        "warp error never leave their range. Avg. is the mean of the per-corruption means; its "
        "interval resamples episodes, because the corruptions reuse the same episodes. Δ is a "
        "method minus the unwrapped agent on the same episodes, all terms resampled together "
        "(paired), from the exact means, with a sign-flip permutation test; bold and "
        "'significant' need the interval to exclude zero and the test's p < 0.05. "
        "Recovery = (SR_dec - SR_cor) / (SR_clean - SR_cor) on "
        "matched episodes (SR_clean: the unwrapped agent's clean SR on the corrupted arms' "
        "episodes); draws where corruption took nothing away count as unbounded. Per corruption: "
        "exact McNemar tests, Holm-adjusted over every method and corruption.",
        "",
        "**What is and is not significant.** " + data.stats.significance_line(),
        "",
        "## 1. Unwrapped agent under each corruption (SR, SPL in %)",
        "",
        table_unwrapped(data),
        "",
        "## 2. Methods x corruptions (SR, SPL, nDTW in %)",
        "",
        table_methods(data),
        "",
        table_paired(data),
        "",
        "Recovery ratio (SR_dec - SR_cor) / (SR_clean - SR_cor) per corruption, matched episodes:",
        "",
        table_recovery(data),
        "",
        "## 3. Warp error of the frames the agent saw (lower is better)",
        "",
        "Lai et al.'s warp error between consecutive frames the agent saw, with the exact flow of "
        "the clean frames from depth and pose (occlusions masked), averaged per episode"
        + (
            f", on the first {cfg.get('warp_episodes')} episodes of each arm"
            if cfg.get("warp_episodes")
            else ""
        )
        + ". Each arm is scored on its own trajectory, so arms whose actions differ are scored on "
        "different frames and motions (the decision-fidelity replay scores every arm on the same "
        "frames).",
        "",
        table_warp(data),
        "",
        "## 4. Latency and peak memory per frame",
        "",
        table_latency(data),
        "",
        "Peak memory is the extra resident memory during a call "
        f"(probe: {sorted({r.get('memory_probe') for r in data.records})}). The last column is "
        "the share of frames on which FlowDec's temporal pass (c3) ran: its cost on top of c1.",
        "",
        "## 5. Clean-condition cost",
        "",
        table_clean(data),
        "",
        "## 6. Unparsable agent outputs and other metrics per arm",
        "",
        table_unparsable(data),
        "",
        *(fidelity_section(fidelity, 7) if fidelity else []),
        "## Figures",
        "",
    ]
    for title, p in figs:
        lines += [f"### {title}", "", f"![{title}]({p.relative_to(out_dir)})", ""]
    report = out_dir / "report.md"
    report.write_text("\n".join(lines))
    summary = {
        "|".join(map(str, cond)): {
            "n": s.n,
            "metrics": {k: vars(v) for k, v in s.metrics.items()},
            "warp_error": vars(s.warp_error) if s.warp_error else None,
            "unparsable": s.unparsable,
            "agent_calls": s.agent_calls,
            "decorruptor_ms_per_frame": s.decorruptor_ms_per_frame,
            "agent_ms_per_frame": s.agent_ms_per_frame,
            "decorruptor_peak_mb": s.decorruptor_peak_mb,
            "agent_peak_mb": s.agent_peak_mb,
        }
        for cond, s in data.summaries.items()
    }
    summary["paired"] = data.stats.to_json()
    if fidelity is not None:
        summary["fidelity"] = fidelity_summary(fidelity)
    (out_dir / "summary.json").write_text(
        json.dumps(summary, indent=1, sort_keys=True, default=_json_default) + "\n"
    )
    return report


def _json_default(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return str(x)


def load_fidelity_data(run_dir: str | Path) -> ReportData:
    """The decision-fidelity replay of a run (``run_dir/fidelity``), checked complete."""
    manifest, records = load_fidelity(run_dir)
    summaries = aggregate(records, [tuple(k) for k in manifest["units"]])
    return ReportData(summaries, records, manifest, metric_set=FIDELITY_METRICS)


def table_fidelity_clean(data: ReportData) -> str:
    """Each method on clean frames against the clean reference (the unwrapped agent's own
    decisions): what a decorruptor costs the agent when nothing is corrupted."""
    if data.clean is None:
        return "_No clean condition in this replay._"
    header = ["Method", "Decision fidelity [95% CI]", "Command fidelity", "TV", "PSNR (dB)"]
    rows = []
    for m in data.methods:
        s = data.get(m, *data.clean)
        if s is None:
            continue
        psnr = s.metrics.get("psnr")
        rows.append(
            [
                method_label(m),
                fmt_pct(s.metrics.get("agreement")),
                fmt_pct(s.metrics.get("command_agreement"), ci=False),
                fmt_pct(s.metrics.get("tv"), ci=False),
                "identical" if psnr is None else f"{psnr.mean:.2f}",
            ]
        )
    return md_table(header, rows)


def fidelity_section(data: ReportData, number: int) -> list[str]:
    """The report's decision-fidelity section (tables, significance line, cost)."""
    opts = data.manifest.get("fidelity", {})
    frames = {m: _method_latency(data, m) for m in data.methods}
    cost = ", ".join(
        f"{method_label(m)} {fmt_num(v['dec_ms'], 1)} ms decorruptor + "
        f"{fmt_num(v['agent_ms'], 1)} ms agent per frame"
        for m, v in frames.items()
    )
    n_frames = sum(int(r.get("steps") or 0) for r in data.records)
    return [
        f"## {number}. Paired decision fidelity (replay along the clean agent's trajectory)",
        "",
        "Every arm replays each episode along the clean unwrapped agent's own trajectory "
        "(teacher forcing: the same frames, motion and true atomic actions for every arm"
        + (f", first {opts['max_steps']} steps" if opts.get("max_steps") else "")
        + "). At every step the arm's agent, with its own history of the frames it saw, "
        "decides afresh. Decision fidelity: the share of steps whose first atomic action "
        "equals the clean agent's; command fidelity: the whole command; TV: total variation "
        "between the two distributions over the valid commands; PSNR: the frames the agent saw "
        "against the clean ones. Per-episode means; intervals and tests as above (sign-flip "
        "tests per corruption). Recovery = (F_dec - F_cor) / (1 - F_cor), the share of the "
        f"lost agreement won back. {n_frames} replayed frames.",
        "",
        "**What is and is not significant (fidelity).** "
        + data.stats.significance_line(("agreement", "psnr")),
        "",
        table_methods(data),
        "",
        table_paired(data, "agreement", "Decision fidelity"),
        "",
        "On clean frames (the reference is the unwrapped agent itself, 100%):",
        "",
        table_fidelity_clean(data),
        "",
        "Warp error on the replayed frames (every arm on identical frames and motion):",
        "",
        table_warp(data),
        "",
        f"Cost of the replay: {cost}.",
        "",
    ]


def fidelity_summary(data: ReportData) -> dict[str, Any]:
    return {
        "|".join(map(str, cond)): {
            "n": s.n,
            "metrics": {k: vars(v) for k, v in s.metrics.items()},
            "warp_error": vars(s.warp_error) if s.warp_error else None,
        }
        for cond, s in data.summaries.items()
    } | {"paired": data.stats.to_json(), "options": data.manifest.get("fidelity")}


def write_fidelity_report(run_dir: str | Path, out_dir: str | Path | None = None) -> Path:
    """``report.md`` and ``summary.json`` of a replay-only run (no closed-loop records)."""
    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "report"
    out_dir.mkdir(parents=True, exist_ok=True)
    data = load_fidelity_data(run_dir)
    cfg = data.manifest.get("config", {})
    lines = [
        f"# FlowDec benchmark report: {data.agent} (decision fidelity only)",
        "",
        f"- Run folder: `{run_dir}`; {_code_line(data.manifest)}",
        f"- Split `{cfg.get('split')}`, frame size {cfg.get('frame_size')}, step cap "
        f"{cfg.get('max_steps')}, seeds {cfg.get('seeds')}; methods: "
        f"{', '.join(method_label(m) for m in data.methods)}",
        "- Checkpoints: "
        + (
            ", ".join(f"`{k}` {v[:12]}" for k, v in data.manifest.get("checkpoints", {}).items())
            or "none"
        ),
        "",
        *fidelity_section(data, 1),
    ]
    report = out_dir / "report.md"
    report.write_text("\n".join(lines))
    (out_dir / "summary.json").write_text(
        json.dumps(
            {"fidelity": fidelity_summary(data)}, indent=1, sort_keys=True, default=_json_default
        )
        + "\n"
    )
    return report


@contextlib.contextmanager
def unpacked_run(folder: str | Path) -> Iterator[Path]:
    """A temporary copy of a committed run folder (``manifest.json``, ``results/part-*.jsonl``
    gunzipped from ``.jsonl.gz``, ``frames/`` and ``fidelity/``) that the readers of a live run
    folder accept; removed on exit."""
    import gzip
    import shutil
    import tempfile

    folder = Path(folder)

    def copy_parts(src_dir: Path, dst_dir: Path) -> int:
        dst_dir.mkdir(parents=True)
        parts = sorted(src_dir.glob("part-*.jsonl*"))
        for part in parts:
            opener = gzip.open if part.suffix == ".gz" else open
            with (
                opener(part, "rb") as src,
                open(dst_dir / part.name.removesuffix(".gz"), "wb") as d,
            ):
                shutil.copyfileobj(src, d)
        return len(parts)

    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp)
        closed_loop = (folder / "manifest.json").is_file()
        if closed_loop:
            shutil.copy(folder / "manifest.json", run / "manifest.json")
        if not copy_parts(folder / "results", run / "results") and closed_loop:
            raise ResultsError(f"{folder}: no results/part-*.jsonl[.gz] to read")
        if (folder / "frames").is_dir():
            shutil.copytree(folder / "frames", run / "frames")
        fid = folder / "fidelity"
        if (fid / "manifest.json").is_file():
            (run / "fidelity").mkdir()
            shutil.copy(fid / "manifest.json", run / "fidelity" / "manifest.json")
            copy_parts(fid / "results", run / "fidelity" / "results")
        yield run


def rerender(folder: str | Path, report_dir: str | Path | None = None) -> Path:
    """Re-render a committed run folder (``manifest.json`` and ``results/part-*.jsonl[.gz]``)
    with this code: the records are copied (gunzipped) into a temporary run folder and the
    report written to ``report_dir`` (default ``folder/report``); strips drawn from frames
    that were not committed are kept as they are."""
    folder = Path(folder)
    out = Path(report_dir) if report_dir is not None else folder / "report"
    with unpacked_run(folder) as run:
        report = write_report(run, out)
        text = report.read_text().replace(f"`{run}`", f"`{folder}` (re-rendered)")
        report.write_text(text)
    return report


def headline_table(run_dir: str | Path) -> str:
    """The short table the CLI and demo print: SR (%) per method and condition, and recovery."""
    data = load_report_data(run_dir)
    return table_methods(data) if data.corrupted else table_unwrapped(data)


def main(argv: list[str] | None = None) -> int:
    """``python -m evaluation.harness.report FOLDER...``: re-render committed run folders."""
    import argparse

    parser = argparse.ArgumentParser(description=rerender.__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+")
    args = parser.parse_args(argv)
    for folder in args.folders:
        print(rerender(folder))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
