"""Summaries of per-sample evaluation records: means with confidence intervals, the paper's Table 2
layout, CSV / JSON, a bar chart, and merging several runs into one table.

    python -m agents.report runs/random runs/retrieval ... [--markdown docs/results.md] [--png P]

A run folder is what `agents.evaluate` writes (records.jsonl + summary.json). With --markdown the
table replaces the text between `<!-- table:start -->` and `<!-- table:end -->` in that file
(`--marker NAME`: between `<!-- NAME:start -->` and `<!-- NAME:end -->`).
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from mg_env.cache import atomic_write_bytes, atomic_write_json
from mg_env.cli import Parser, about, run

HAND_TITLES = {"allegro": "Allegro", "shadow": "Shadow", "panda": "Panda"}
# Table 2 columns per hand: (record field, column title, decimals)
TABLE_METRICS = (("cd_cm", "CD", 2), ("pen_cm", "Pen-d", 2), ("success", "Suc.", 2), ("q1", "Q1", 3))
EXTRA_METRICS = (("on_part", "part hit (mid)", 2), ("finger_jaccard", "finger IoU (high)", 2),
                 ("time_s", "s / grasp", 3))
ROBUST_METRIC = ("robust_success", "robust Suc.", 2)  # fraction of K perturbed trials held (evaluate --robust)
ALL_METRICS = TABLE_METRICS + EXTRA_METRICS + (ROBUST_METRIC,)
# What a merged table's rows must share: the same samples judged the same way on the same geometry
SAME_IN_A_TABLE = ("dataset_sha256", "split", "protocol", "engine")
N_BOOTSTRAP = 1000  # resamples for the 95% intervals: +-0.01 on a 0.5 rate is well below the spread we report
CONFIDENCE = 0.95


def wilson(k: float, n: float, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial rate k / n (exact-coverage-ish even at k = 0 or n); k and n
    may be fractional (an effective sample size, `average_rate_interval`)."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def bootstrap_mean(groups: list[np.ndarray], seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of the mean of the group means, resampling within each group (one
    group per hand: the average column weights the hands equally, as the paper's does)."""
    groups = [np.asarray(g, dtype=np.float64) for g in groups if len(g)]
    if not groups:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    stats = np.zeros(N_BOOTSTRAP)
    for g in groups:
        idx = rng.integers(len(g), size=(N_BOOTSTRAP, len(g)))
        stats += g[idx].mean(1)
    stats /= len(groups)
    a = (1 - CONFIDENCE) / 2
    return (float(np.quantile(stats, a)), float(np.quantile(stats, 1 - a)))


def average_rate_interval(groups: list[np.ndarray]) -> tuple[float, float]:
    """Wilson interval of the equal-weight mean of per-hand success rates, with the stratified mean's
    effective sample size n_eff = 1 / sum_h (w^2 / n_h), w = 1 / hands (= the pooled n when the hands
    have equal n). A bootstrap here would say 0.00-0.00 for a row without a single success."""
    groups = [np.asarray(g, dtype=np.float64) for g in groups if len(g)]
    if not groups:
        return (math.nan, math.nan)
    w = 1.0 / len(groups)
    n_eff = 1.0 / sum(w * w / len(g) for g in groups)
    p = float(np.mean([g.mean() for g in groups]))
    return wilson(p * n_eff, n_eff)


def _values(records: list[dict], field: str) -> np.ndarray:
    return np.asarray([float(r[field]) for r in records if r.get(field) is not None], dtype=np.float64)


def summarise(records: list[dict], agent: str, meta: dict | None = None) -> dict:
    """{"agent", "hands": {hand: {metric: {mean, lo, hi, n}}}, "average": {...}, "meta"}."""
    hands = [h for h in HAND_TITLES if any(r["hand"] == h for r in records)]
    hands += sorted({r["hand"] for r in records} - set(hands))
    out = {"agent": agent, "n": len(records), "hands": {}, "average": {}, "meta": meta or {}}
    for field, _, _ in ALL_METRICS:
        groups = []
        for h in hands:
            v = _values([r for r in records if r["hand"] == h], field)
            groups.append(v)
            if field == "success":
                lo, hi = wilson(int(v.sum()), len(v))
            elif not len(v):
                lo, hi = (math.nan, math.nan)
            else:
                lo, hi = bootstrap_mean([v])
            out["hands"].setdefault(h, {})[field] = {
                "mean": float(v.mean()) if len(v) else None, "lo": lo, "hi": hi, "n": int(len(v))}
        means = [g.mean() for g in groups if len(g)]
        lo, hi = average_rate_interval(groups) if field == "success" else bootstrap_mean(groups) if means else (math.nan, math.nan)
        out["average"][field] = {"mean": float(np.mean(means)) if means else None, "lo": lo, "hi": hi,
                                 "n": int(sum(len(g) for g in groups))}
    if out["average"]["time_s"]["n"]:
        out["average"]["time_s"]["median"] = float(np.median(_values(records, "time_s")))
    return out


# --- tables ------------------------------------------------------------------------------------------
def _fmt(x, decimals: int) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{decimals}f}"


def row_name(s: dict) -> str:
    """The row's name; an agent that reads the samples' ground truth is marked (a ceiling, not a method)."""
    return s["agent"] + (" (reads ground truth)" if s.get("meta", {}).get("reads_ground_truth") else "")


def table_markdown(summaries: list[dict], hands: list[str] | None = None) -> str:
    """Table 2 layout (rows: agents; per hand CD / Pen-d / Suc. / Q1, then the average), followed by
    the intention and time figures the paper does not tabulate."""
    hands = hands or [h for h in HAND_TITLES if any(h in s["hands"] for s in summaries)]
    cols = [(h, HAND_TITLES.get(h, h)) for h in hands] + [("average", "Average")]
    lines = ["| Method | " + " | ".join(f"{t} {m[1]}" for _, t in cols for m in TABLE_METRICS) + " |",
             "|---|" + "---|" * (len(cols) * len(TABLE_METRICS))]
    for s in summaries:
        cells = []
        for h, _ in cols:
            block = s["average"] if h == "average" else s["hands"].get(h, {})
            cells += [_fmt(block.get(f, {}).get("mean"), d) for f, _, d in TABLE_METRICS]
        lines.append(f"| {row_name(s)} | " + " | ".join(cells) + " |")
    robust = any(s["average"].get(ROBUST_METRIC[0], {}).get("n") for s in summaries)
    lines += ["", "| Method | n | " + " | ".join(f"{t} {m[1]}" for _, t in cols for m in EXTRA_METRICS[:2])
              + " | s / grasp (mean) | s / grasp (median) |" + "".join(f" {t} robust Suc. |" for _, t in cols if robust),
              "|---|---|" + "---|" * (len(cols) * (3 if robust else 2) + 2)]
    for s in summaries:
        cells = []
        for h, _ in cols:
            block = s["average"] if h == "average" else s["hands"].get(h, {})
            for f, _, d in EXTRA_METRICS[:2]:
                m = block.get(f, {})
                cells.append(f"{_fmt(m.get('mean'), d)} ({m.get('n', 0)})")
        t = s["average"]["time_s"]
        cells += [_fmt(t.get("mean"), 3), _fmt(t.get("median"), 3)]
        if robust:
            for h, _ in cols:
                block = s["average"] if h == "average" else s["hands"].get(h, {})
                cells.append(_fmt(block.get(ROBUST_METRIC[0], {}).get("mean"), ROBUST_METRIC[2]))
        lines.append(f"| {row_name(s)} | {s['n']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_csv(summaries: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["agent", "hand", "metric", "mean", "ci_lo", "ci_hi", "n"])
    for s in summaries:
        for h, block in [*s["hands"].items(), ("average", s["average"])]:
            for f, _, _ in ALL_METRICS:
                if f not in block:  # a summary written before the metric existed
                    continue
                m = block[f]
                w.writerow([row_name(s), h, f, m["mean"], m["lo"], m["hi"], m["n"]])
    return buf.getvalue()


def bar_chart(summaries: list[dict], path: str | Path) -> Path:
    """CD and Suc. per hand and agent, with the 95% intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hands = [h for h in HAND_TITLES if any(h in s["hands"] for s in summaries)] + ["average"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    width = 0.8 / max(1, len(summaries))
    x = np.arange(len(hands))
    for ax, (field, title) in zip(axes, (("cd_cm", "CD (cm, lower is better)"), ("success", "Suc. (higher is better)"))):
        for k, s in enumerate(summaries):
            blocks = [s["average"] if h == "average" else s["hands"].get(h, {}) for h in hands]
            m = np.array([b.get(field, {}).get("mean") or 0.0 for b in blocks])
            lo = np.array([b.get(field, {}).get("lo", np.nan) for b in blocks], dtype=float)
            hi = np.array([b.get(field, {}).get("hi", np.nan) for b in blocks], dtype=float)
            err = np.nan_to_num(np.stack([m - lo, hi - m]).clip(min=0))
            ax.bar(x + (k - (len(summaries) - 1) / 2) * width, m, width, yerr=err, capsize=2, label=s["agent"])
        ax.set_xticks(x, [HAND_TITLES.get(h, h.title()) for h in hands])
        ax.set_title(title)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06 * (1 + (len(labels) - 1) // 4), 1, 1))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def write_outputs(summary: dict, out: Path) -> None:
    """summary.json, summary.csv, table.md and bars.png of one run folder (all atomic)."""
    atomic_write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "summary.csv", table_csv([summary]).encode())
    atomic_write_bytes(out / "table.md", table_markdown([summary]).encode())
    bar_chart([summary], out / "bars.png")


# --- merging runs --------------------------------------------------------------------------------------
def load_run(folder: str | Path) -> dict:
    p = Path(folder) / "summary.json"
    if not p.exists():
        raise FileNotFoundError(f"{folder} has no summary.json: not a finished agents.evaluate run")
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p} is not valid JSON ({e}): rerun agents.evaluate on {folder}") from None


def check_comparable(summaries: list[dict], names: list[str]) -> None:
    """One table compares runs of the same samples judged the same way: refuse runs that differ in the
    dataset (its checksum), split, protocol or engine, or that judged an object with other geometry."""
    metas = [s.get("meta", {}) for s in summaries]
    for key in SAME_IN_A_TABLE:
        values = {str(m.get(key, "physx" if key == "engine" else None)) for m in metas}
        if len(values) > 1:
            got = ", ".join(f"{n}: {m.get(key, 'physx' if key == 'engine' else None)}" for n, m in zip(names, metas))
            raise ValueError(f"runs differ in {key} ({got}): one table compares runs of the same samples judged "
                             "the same way; report them separately")
    seen: dict[str, tuple[str, str]] = {}
    for n, m in zip(names, metas):
        for obj, g in (m.get("geometry") or {}).items():
            first = seen.setdefault(obj, (g, n))
            if first[0] != g:
                raise ValueError(f"runs judged {obj} with other geometry ({first[1]}: {first[0]}, {n}: {g}); "
                                 "re-run one of them on this machine's library")


def replace_between_markers(path: Path, text: str, start: str = "<!-- table:start -->",
                            end: str = "<!-- table:end -->") -> None:
    doc = path.read_text()
    if start not in doc or end not in doc:
        raise ValueError(f"{path} has no {start} ... {end} markers to put the table between")
    a, b = doc.index(start) + len(start), doc.index(end)
    atomic_write_bytes(path, (doc[:a] + "\n" + text + doc[b:]).encode())


def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__)
    p.add_argument("runs", nargs="+", help="run folders written by agents.evaluate")
    p.add_argument("--markdown", help="a Markdown file with <!-- table:start --> / <!-- table:end --> markers")
    p.add_argument("--marker", default="table", help="marker name: <!-- NAME:start --> ... <!-- NAME:end -->")
    p.add_argument("--png", help="write a merged bar chart here")
    p.add_argument("--csv", help="write the merged CSV (with intervals) here")
    a = p.parse_args(argv)
    with about("runs"):
        summaries = [load_run(r) for r in a.runs]
        check_comparable(summaries, a.runs)
    md = table_markdown(summaries)
    print(md)
    if a.markdown:
        with about("--markdown"):
            replace_between_markers(Path(a.markdown), md, f"<!-- {a.marker}:start -->", f"<!-- {a.marker}:end -->")
    if a.png:
        with about("--png"):
            bar_chart(summaries, a.png)
    if a.csv:
        with about("--csv"):
            atomic_write_bytes(Path(a.csv), table_csv(summaries).encode())
    return 0


def cli() -> None:
    """Console entry point `mg-report`."""
    raise SystemExit(run(main))


if __name__ == "__main__":
    raise SystemExit(run(main))
