"""Evaluation reports: per-episode tables, summary.json, Markdown, and a self-contained HTML page.

`write_report` turns what `drive.evaluate` measured into files people read; `compare_reports` merges
earlier reports on the same seeds into one. Plots are matplotlib PNGs and videos H.264 MP4s, both
embedded in the HTML as base64, so the page opens anywhere on its own.
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from drive.envs import traffic_settings
from drive.metrics import HIGHER_IS_BETTER, PAIRED_METRICS, MetricsConfig, summarize_report
from drive.runs import check_not_an_input, open_run, read_json, write_json

logger = logging.getLogger(__name__)

# The comparison table, in reading order: (summary key, label, unit, one-line definition). Shares (0-1) are
# shown in percent; docs/METRICS.md defines each metric in full.
TABLE: tuple[tuple[str, str, str, str], ...] = (
    ("collision_rate", "collision rate", "%", "episodes that end in a collision"),
    (
        "at_fault_collision_rate",
        "at-fault collision rate",
        "%",
        "collisions the ego caused: front, stopped partner, or its own lane change",
    ),
    (
        "severe_collision_rate",
        "severe collision rate (>= 11 m/s)",
        "%",
        "collisions at 11 m/s of relative speed or more",
    ),
    ("collisions_per_1000_km", "collisions per 1,000 km", "", "collisions over the distance driven"),
    (
        "drivable_area_violation_rate",
        "drivable-area violations",
        "%",
        "episodes with a corner of the ego off every lane",
    ),
    (
        "direction_multiplier",
        "driving direction",
        "",
        "1 unless the ego drove backward (0.5, 0) or against the road",
    ),
    ("ttc_pass_rate", "min TTC > 0.95 s", "%", "episodes whose time to collision never fell to 0.95 s"),
    ("min_ttc_s", "min TTC (capped at 3 s)", "s", "the smallest box time to collision of the episode"),
    (
        "time_ttc_below_1_5_s",
        "time with TTC < 1.5 s",
        "s",
        "seconds per episode spent closer than 1.5 s to a collision",
    ),
    (
        "tailgating_share",
        "tailgating (headway < 0.9 s)",
        "%",
        "share of time following the leader closer than 0.9 s",
    ),
    ("headway_below_2_s_share", "headway < 2 s", "%", "share of time inside the two-second rule"),
    (
        "speed_compliance",
        "speed compliance",
        "%",
        "100% unless the ego exceeded the limit (nuPlan's penalty)",
    ),
    (
        "progress_ratio",
        "progress vs rule",
        "%",
        "distance along the road against the rule expert's on the same seed, capped at 100%",
    ),
    ("completion", "completion", "%", "share of the episode's duration survived"),
    ("mean_speed_mps", "mean speed", "m/s", "mean speed of the ego"),
    (
        "speed_vs_traffic",
        "speed / traffic speed",
        "",
        "ego speed over the mean speed of traffic within 100 m",
    ),
    (
        "comfort_rate",
        "comfortable episodes (nuPlan bounds)",
        "%",
        "episodes with every acceleration, jerk and yaw sample within nuPlan's bounds",
    ),
    (
        "comfort_pct",
        "graded comfort",
        "%",
        "time not tainted by a comfort violation in the 3 s before (SMARTS)",
    ),
    ("lane_changes_per_km", "lane changes", "/km", "lane changes per kilometre"),
    ("ping_pongs", "ping-pongs per episode", "", "lane changes reversed within 4 s"),
    ("setpoint_changes_per_min", "speed set-point changes", "/min", "changes of the target speed per minute"),
    (
        "autonomy_pct",
        "autonomy (counting)",
        "%",
        "Nvidia's (1 - interventions x 6 s / time) x 100; below 0 when a policy needs more than one intervention every 6 s",
    ),
    (
        "autonomy_takeover_pct",
        "autonomy (takeover)",
        "%",
        "the same with a safety driver taking over for 6 s after each trigger",
    ),
    (
        "interventions_per_100_km",
        "interventions per 100 km",
        "",
        "autonomy triggers over the distance driven",
    ),
    (
        "score",
        "highway closed-loop score",
        "",
        "nuPlan's score on highway-env: 0 for a collision, road departure or no progress",
    ),
    ("score_graded", "score, graded comfort", "", "the same score with graded comfort"),
    (
        "driving_score",
        "driving score (CARLA-style)",
        "",
        "completion x 0.6 per collision x the minimum-speed factor",
    ),
    ("return_mean", "return", "", "highway-env's reward summed over the episode"),
)
LABELS = {key: label for key, label, _, _ in TABLE}
UNITS = {key: unit for key, _, unit, _ in TABLE}
# Summary figures that are shares of 0-1: reports show them times 100, in percent.
SHARES = {
    "collision_rate",
    "at_fault_collision_rate",
    "severe_collision_rate",
    "drivable_area_violation_rate",
    "ttc_pass_rate",
    "tailgating_share",
    "headway_below_2_s_share",
    "speed_compliance",
    "progress_ratio",
    "completion",
    "comfort_rate",
    "making_progress_rate",
}
# Comfort and manoeuvre figures: compared only between policies that crash about as often (an episode that
# ends in a crash after a few quiet seconds looks comfortable).
COMFORT = {"comfort_rate", "comfort_pct", "lane_changes_per_km", "ping_pongs", "setpoint_changes_per_min"}
# Metrics drawn as bar charts with intervals.
CHARTS = (
    "collision_rate",
    "at_fault_collision_rate",
    "score",
    "return_mean",
    "mean_speed_mps",
    "autonomy_pct",
    "comfort_pct",
    "ttc_pass_rate",
    "tailgating_share",
)
PAIRED_LABELS = {
    "score": "score",
    "return": "return",
    "collision": "collisions (points of %)",
    "at_fault_collision": "at-fault collisions (points of %)",
    "mean_speed_mps": "mean speed (m/s)",
    "min_ttc_s": "min TTC (s)",
    "comfort_pct": "graded comfort (points of %)",
}
METRICS_DOC = Path(__file__).resolve().parents[1] / "docs" / "METRICS.md"
COMFORT_NOTE = (
    "highway-env's discrete meta-actions jump the acceleration to about ±8 m/s² and change lane in about 1.4 s, "
    "so almost every lane change breaks nuPlan's comfort bounds: for discrete policies read comfort as economy of "
    "manoeuvres (graded comfort, manoeuvre rates); for continuous policies the bounds hold as they stand."
)


def _fmt(value: Any, unit: str = "") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, (int, float)):
        magnitude = abs(value)
        text = f"{value:.0f}" if magnitude >= 100 else f"{value:.2f}" if magnitude >= 1 else f"{value:.3f}"
        return text + (f" {unit}" if unit else "")
    return str(value)


def _scaled(value: Any, key: str) -> Any:
    return 100 * value if key in SHARES and isinstance(value, (int, float)) else value


def _cell(values: dict[str, Any], key: str, unit: str) -> str:
    """A figure with its 95% interval, shares in percent: `4.8% [3.2, 7.0]`."""
    ci = values.get(f"{key}_ci")
    value = _scaled(values.get(key), key)
    if unit == "%":
        text = "–" if value is None or not math.isfinite(value) else f"{value:.1f}%"
        if ci and ci[0] is not None:
            text += f" [{_scaled(ci[0], key):.1f}, {_scaled(ci[1], key):.1f}]"
        return text
    text = _fmt(value, unit)
    if ci and ci[0] is not None:
        text += f" [{_fmt(ci[0])}, {_fmt(ci[1])}]"
    return text


def _comparable(values: dict[str, Any], base: dict[str, Any]) -> bool:
    """Whether two policies crash about as often (their collision intervals overlap): only then is comfort
    compared."""
    a, b = values.get("collision_rate_ci"), base.get("collision_rate_ci")
    return not (a and b and None not in a and None not in b and (a[0] > b[1] or a[1] < b[0]))


def _separation(values: dict[str, Any], base: dict[str, Any], key: str) -> str:
    """'better' / 'worse' when this policy's interval does not overlap the first policy's, else ''."""
    a, b = values.get(f"{key}_ci"), base.get(f"{key}_ci")
    if not a or not b or None in a or None in b or values is base:
        return ""
    if key in COMFORT and not _comparable(values, base):
        return "unjudged"
    if a[0] > b[1] or a[1] < b[0]:
        higher = a[0] > b[1]
        return "better" if higher == HIGHER_IS_BETTER.get(key, True) else "worse"
    return ""


def _paired_cell(values: dict[str, Any], metric: str) -> str:
    diff, ci = values.get(f"paired_{metric}_diff"), values.get(f"paired_{metric}_diff_ci") or [None, None]
    p = values.get(f"paired_{metric}_diff_p")
    if metric in ("collision", "at_fault_collision") and diff is not None:  # shares: in points of percent
        diff, ci = 100 * diff, [None if c is None else 100 * c for c in ci]
    sign = "+" if isinstance(diff, (int, float)) and diff > 0 else ""
    return f"{sign}{_fmt(diff)} [{_fmt(ci[0])}, {_fmt(ci[1])}]" + (f" p={_fmt_p(p)}" if p is not None else "")


def _fmt_p(p: float) -> str:
    return "<0.001" if p < 0.001 else f"{p:.3f}"


PAIRED_NOTE = (
    "mean difference [95% bootstrap interval over seeds] and the p-value of no difference: McNemar's exact "
    "test for collisions (on the seeds where exactly one of the two crashed), the paired bootstrap otherwise"
)


def _bucket_rows(summary: dict[str, Any]) -> list[list[str]]:
    """[bucket, seeds, one collision rate per policy] for each difficulty bucket."""
    labels = list(summary["policies"])
    rows = []
    for bucket in summary.get("buckets", []):
        cells = []
        for label in labels:
            rate, ci = bucket["collision_rate"][label], bucket["collision_ci"][label]
            cells.append("–" if rate is None else f"{100 * rate:.1f}% [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]")
        rows.append([bucket["bucket"], str(bucket["seeds"]), *cells])
    return rows


BUCKETS_NOTE = "Collision rate on the seeds grouped by who crashes there [95% Wilson interval]"


def _leader(summary: dict[str, Any], key: str, lowest: bool) -> tuple[str, list[str]]:
    """The policy with the best `key`, and the others whose intervals overlap its interval."""
    policies = summary["policies"]
    usable = [n for n in policies if policies[n].get(key) is not None]
    best = (min if lowest else max)(usable, key=lambda n: policies[n][key])
    low, high = policies[best].get(f"{key}_ci") or [None, None]
    tied = [
        n
        for n in usable
        if n != best
        and low is not None
        and (ci := policies[n].get(f"{key}_ci"))
        and ci[0] is not None
        and ci[0] <= high
        and ci[1] >= low
    ]
    return best, tied


def verdict(summary: dict[str, Any]) -> list[str]:
    """The report's opening: which policy is safest, which scores best, which gates failed."""
    policies = summary["policies"]
    lines = []
    for key, lowest, what in (("collision_rate", True, "Safest"), ("score", False, "Best score")):
        best, tied = _leader(summary, key, lowest)
        text = f"{what}: {best}, {LABELS[key]} {_cell(policies[best], key, UNITS[key])}"
        if tied:
            text += f"; {', '.join(tied)} cannot be told apart from it (their intervals overlap)"
        lines.append(text + ".")
    gates = summary.get("gates") or {}
    if gates.get("failed"):
        lines.append(f"Gates failed: {'; '.join(gates['failed'])}.")
    elif gates.get("below") or gates.get("above"):
        bounds = [f"{k} >= {v}" for k, v in gates.get("below", {}).items()]
        bounds += [f"{k} <= {v}" for k, v in gates.get("above", {}).items()]
        lines.append(f"Every policy passed its gates ({', '.join(bounds)}).")
    else:
        lines.append("No gates were set (drive eval --fail-below / --fail-above).")
    return lines


def markdown_summary(summary: dict[str, Any]) -> str:
    labels = list(summary["policies"])
    base = summary["policies"][labels[0]]
    lines = [
        f"# Evaluation on {summary['scenario']}",
        "",
        *verdict(summary),
        "",
        f"Seeds {summary['seeds'][0]}–{summary['seeds'][1]} (held out), the same for every policy. "
        "Intervals are 95%: Wilson for rates, bootstrap over episodes for means. ▲/▼: the interval does not "
        f"overlap {labels[0]}'s (better/worse); ○: comfort not compared, the two crash at different rates.",
        "",
        "| metric | " + " | ".join(labels) + " |",
        "|---|" + "---|" * len(labels),
        "| episodes | " + " | ".join(str(summary["policies"][n]["episodes"]) for n in labels) + " |",
    ]
    for key, label, unit, _ in TABLE:
        cells = []
        for name in labels:
            values = summary["policies"][name]
            mark = {"better": " ▲", "worse": " ▼", "unjudged": " ○"}.get(_separation(values, base, key), "")
            cells.append(_cell(values, key, unit) + mark)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    if len(labels) > 1:
        lines += [
            f"Paired on the shared seeds, each policy minus {labels[0]}: {PAIRED_NOTE}.",
            "",
            "| policy | " + " | ".join(PAIRED_LABELS[m] for m in PAIRED_METRICS) + " |",
            "|---|" + "---|" * len(PAIRED_METRICS),
        ]
        for name in labels[1:]:
            values = summary["policies"][name]
            lines.append(
                f"| {name} | " + " | ".join(_paired_cell(values, metric) for metric in PAIRED_METRICS) + " |"
            )
        lines.append("")
    if summary.get("buckets"):
        lines += [
            f"{BUCKETS_NOTE}:",
            "",
            "| bucket | seeds | " + " | ".join(labels) + " |",
            "|---|---|" + "---|" * len(labels),
            *("| " + " | ".join(row) + " |" for row in _bucket_rows(summary)),
            "",
        ]
    lines += [f"Comfort: {COMFORT_NOTE}", "", "Definitions: docs/METRICS.md.", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------- plots


def _png(figure: Any) -> str:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    plt.close(figure)
    return base64.b64encode(buffer.getvalue()).decode()


def _colours(labels: list[str]) -> dict[str, Any]:
    """One colour per policy, the same in every chart of the report."""
    import matplotlib

    palette = matplotlib.colormaps["tab10"]
    return {label: palette(i % 10) for i, label in enumerate(labels)}


def _bar_charts(summary: dict[str, Any]) -> str:
    import matplotlib.pyplot as plt

    labels = list(summary["policies"])
    colours = _colours(labels)
    figure, axes = plt.subplots(3, 3, figsize=(11, 8))
    for ax, key in zip(axes.flat, CHARTS):
        values = [_scaled(summary["policies"][n].get(key), key) for n in labels]
        cis = [summary["policies"][n].get(f"{key}_ci") or [None, None] for n in labels]
        cis = [[_scaled(c, key) for c in ci] for ci in cis]
        heights = [v if v is not None else 0.0 for v in values]
        # A percentile bootstrap interval can sit beside a skewed mean; clip so error bars stay drawable.
        low = [max(0.0, h - (c[0] if c[0] is not None else h)) for h, c in zip(heights, cis)]
        high = [max(0.0, (c[1] if c[1] is not None else h) - h) for h, c in zip(heights, cis)]
        ax.bar(range(len(labels)), heights, yerr=[low, high], capsize=4, color=[colours[n] for n in labels])
        ax.set_xticks(range(len(labels)), labels, rotation=20, fontsize=8)
        unit = UNITS.get(key, "")
        ax.set_title(LABELS[key] + (f" ({unit})" if unit else ""), fontsize=9)
        if key == "autonomy_pct" and min(c[0] for c in cis if c[0] is not None) < 0:
            ax.axhline(0, color="black", lw=0.6)  # below 0: more than one intervention every 6 s
    figure.tight_layout()
    return _png(figure)


DISTRIBUTIONS = {
    "score": "highway closed-loop score",
    "return": "return",
    "mean_speed_mps": "mean speed (m/s)",
    "min_ttc_s": "min TTC (s, capped at 3)",
}


def _distributions(rows: list[dict[str, Any]], labels: list[str]) -> str:
    import matplotlib.pyplot as plt

    counting = [r for r in rows if r["mode"] == "counting"] or rows
    colours = _colours(labels)
    figure, axes = plt.subplots(1, 4, figsize=(13, 3))
    for ax, (key, title) in zip(axes, DISTRIBUTIONS.items()):
        every = [r[key] for r in counting if r[key] is not None]
        bins = np.histogram_bin_edges(every, bins=20) if every else 20  # shared bins, so bars line up
        for label in labels:
            values = [r[key] for r in counting if r["policy"] == label and r[key] is not None]
            ax.hist(values, bins=bins, alpha=0.5, label=label, color=colours[label])
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("episodes", fontsize=8)
    axes[0].legend(fontsize=7)
    figure.tight_layout()
    return _png(figure)


def _hex(colour: Any) -> str:
    """A matplotlib RGBA colour as #rrggbb, so tables wear the charts' colours."""
    return "#" + "".join(f"{round(255 * c):02x}" for c in colour[:3])


def _span_at_least(ax: Any, span: float) -> None:
    """Widen a y axis to at least `span`: a flat signal (idle's acceleration) is drawn flat, not at 1e-14."""
    low, high = ax.get_ylim()
    if high - low < span:
        middle = (low + high) / 2
        ax.set_ylim(middle - span / 2, middle + span / 2)


def _time_series(path: Path) -> str:
    import matplotlib.pyplot as plt

    data = np.load(path)
    t = data["t_s"]
    figure, axes = plt.subplots(1, 4, figsize=(13, 2.6))
    axes[0].plot(t, data["speed_mps"], label="ego")
    axes[0].plot(t, data["traffic_speed_mps"], label="traffic", alpha=0.6)
    axes[0].set_title("speed (m/s)", fontsize=9)
    axes[0].legend(fontsize=7)
    _span_at_least(axes[0], 5.0)
    axes[1].plot(t, np.minimum(data["ttc_s"], 3.0))
    axes[1].axhline(0.95, color="red", lw=0.8)
    axes[1].set_title("box time to collision (s, capped at 3; red: 0.95 s)", fontsize=9)
    axes[1].set_ylim(0, 3.1)
    axes[2].plot(data["comfort_t_s"], data["comfort_lon_accel_mps2"], label="longitudinal")
    axes[2].plot(data["comfort_t_s"], data["comfort_lat_accel_mps2"], label="lateral")
    axes[2].set_title("acceleration (m/s²)", fontsize=9)
    axes[2].legend(fontsize=7)
    _span_at_least(axes[2], 2.0)
    axes[3].plot(t, data["lane"], drawstyle="steps-post")
    axes[3].set_title("lane", fontsize=9)
    _span_at_least(axes[3], 1.0)
    for ax in axes:
        ax.set_xlabel("t (s)", fontsize=8)
    figure.tight_layout()
    return _png(figure)


def _html_page(
    summary: dict[str, Any], rows: list[dict[str, Any]], folder: Path, videos: dict[str, list[dict[str, Any]]]
) -> str:
    labels = list(summary["policies"])
    base = summary["policies"][labels[0]]
    esc = html.escape
    colours = {n: _hex(c) for n, c in _colours(labels).items()}
    head = "".join(f"<th style='border-bottom: 4px solid {colours[n]}'>{esc(n)}</th>" for n in labels)
    body = [
        "<tr><th>episodes</th>"
        + "".join(f"<td>{summary['policies'][n]['episodes']}</td>" for n in labels)
        + "</tr>"
    ]
    for key, label, unit, definition in TABLE:
        cells = []
        for name in labels:
            values = summary["policies"][name]
            mark = _separation(values, base, key)
            note = " title='not compared: the two crash at different rates'" if mark == "unjudged" else ""
            cells.append(f'<td class="{mark}"{note}>{esc(_cell(values, key, unit))}</td>')
        body.append(f"<tr><th title='{esc(definition)}'>{esc(label)}</th>{''.join(cells)}</tr>")
    definitions = "".join(f"<dt>{esc(label)}</dt><dd>{esc(text)}</dd>" for _, label, _, text in TABLE)
    metrics_doc = (
        f"<a href='{METRICS_DOC.as_uri()}'>docs/METRICS.md</a>"
        if METRICS_DOC.is_file()
        else "docs/METRICS.md"
    )
    opening = "".join(f"<li>{esc(line)}</li>" for line in verdict(summary))
    series = []
    for path in sorted((folder / "frames").glob("*.npz")):
        series.append(
            f"<h3>{esc(path.stem)}</h3><img alt='{esc(path.stem)} time series' src='data:image/png;base64,{_time_series(path)}'>"
        )
    clips = []
    for label, items in videos.items():
        for item in items:
            mp4 = folder / item["mp4"]
            if not mp4.is_file():
                continue
            data = base64.b64encode(mp4.read_bytes()).decode()
            clips.append(
                f"<figure><video controls muted loop src='data:video/mp4;base64,{data}'></video>"
                f"<figcaption>{esc(label)}, seed {item['seed']}: score {_fmt(item['score'])}"
                f"{', collision' if item['collision'] else ''} (MP4: {esc(item['mp4'])})</figcaption></figure>"
            )
    config = esc(json.dumps(summary.get("metrics_config", {}), indent=1))
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>drive eval: {esc(summary["scenario"])}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 2em; max-width: 1300px; }}
table {{ border-collapse: collapse; }} th, td {{ border: 1px solid #ccc; padding: 3px 8px; font-size: 13px; }}
td.better {{ background: #d9f2d9; }} td.worse {{ background: #f8d7d7; }} td.unjudged {{ color: #888; }}
img {{ max-width: 100%; }} #verdict {{ font-size: 16px; }} dt {{ font-weight: bold; }} dd {{ margin: 0 0 4px 1.5em; }}
th[title] {{ cursor: help; text-decoration: underline dotted; }}
figure {{ display: inline-block; margin: 0 1em 1em 0; }} video {{ max-width: 600px; }}
</style></head>
<body>
<h1>drive eval: {esc(summary["scenario"])}</h1>
<ul id="verdict">{opening}</ul>
<p>{len(labels)} policies on held-out seeds {summary["seeds"][0]}–{summary["seeds"][1]}, the same seeds for every policy.
Intervals are 95%: Wilson for rates, bootstrap over episodes for means. Green/red: the interval does not overlap
{esc(labels[0])}'s, better/worse; grey: comfort not compared, the two crash at different rates. Hover a metric for its
definition; all of them are under the table and in {metrics_doc}. Progress is measured against the {esc(str(summary.get("reference_driver", "rule")))} expert
on the same seed; takeover mode hands control to {esc(str(summary.get("fallback", "rule")))} for 6 s after each trigger.</p>
<h2>Comparison</h2>
<table id="comparison"><thead><tr><th>metric</th>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>
<p>{esc(COMFORT_NOTE)}</p>
<details><summary>Definitions</summary><dl>{definitions}</dl></details>
{_paired_html(summary)}
{_buckets_html(summary)}
<h2>Metrics with intervals</h2><img alt="bar charts" src="data:image/png;base64,{_bar_charts(summary)}">
<h2>Distributions over episodes</h2><img alt="distributions" src="data:image/png;base64,{_distributions(rows, labels)}">
<h2>Time series</h2><p>The first seed of every policy (the same traffic), and each policy's worst episodes.</p>
{"".join(series)}
<h2>Worst episodes</h2>{"".join(clips) or "<p>No videos.</p>"}
<h2>Thresholds used</h2><pre>{config}</pre>
<script>
window.addEventListener("load", () => {{
  const images = [...document.images];
  document.body.dataset.imagesOk = images.filter(i => i.complete && i.naturalWidth > 0).length;
  document.body.dataset.imagesTotal = images.length;
  document.body.dataset.tableRows = document.querySelectorAll("#comparison tbody tr").length;
  const videos = [...document.querySelectorAll("video")];
  document.body.dataset.videosTotal = videos.length;
  document.body.dataset.videosOk = 0;
  for (const video of videos) {{
    const decoded = () => {{ if (video.videoWidth > 0) document.body.dataset.videosOk++; }};
    if (video.readyState >= 1) decoded(); else video.addEventListener("loadedmetadata", decoded, {{ once: true }});
  }}
}});
</script>
</body></html>
"""


def _paired_html(summary: dict[str, Any]) -> str:
    labels = list(summary["policies"])
    if len(labels) < 2:
        return ""
    head = "".join(f"<th>{html.escape(PAIRED_LABELS[m])}</th>" for m in PAIRED_METRICS)
    rows = "".join(
        f"<tr><th>{html.escape(n)}</th>"
        + "".join(f"<td>{html.escape(_paired_cell(summary['policies'][n], m))}</td>" for m in PAIRED_METRICS)
        + "</tr>"
        for n in labels[1:]
    )
    return (
        f"<h2>Paired differences</h2><p>Each policy minus {html.escape(labels[0])} on the same seeds: "
        f"{html.escape(PAIRED_NOTE)}.</p><table id='paired'><thead><tr><th>policy</th>{head}</tr></thead><tbody>{rows}</tbody></table>"
    )


def _buckets_html(summary: dict[str, Any]) -> str:
    rows = _bucket_rows(summary)
    if not rows:
        return ""
    head = "".join(f"<th>{html.escape(n)}</th>" for n in ("bucket", "seeds", *summary["policies"]))
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows)
    return (
        f"<h2>By difficulty</h2><p>{html.escape(BUCKETS_NOTE)}.</p>"
        f"<table id='buckets'><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    )


def write_report(
    folder: Path, summary: dict[str, Any], rows: list[dict[str, Any]], videos: dict[str, list[dict[str, Any]]]
) -> None:
    """Write episodes.csv/.parquet, summary.json, summary.md and report.html into `folder`."""
    import pandas as pd

    folder.mkdir(parents=True, exist_ok=True)
    table = pd.DataFrame(rows)
    table.to_csv(folder / "episodes.csv", index=False)
    table.to_parquet(folder / "episodes.parquet", index=False)
    write_json(folder / "summary.json", {**summary, "videos": videos})
    (folder / "summary.md").write_text(markdown_summary(summary))
    (folder / "report.html").write_text(_html_page(summary, rows, folder, videos))


class ReportError(ValueError):
    """Reports that cannot be merged; the message says why."""


def compare_reports(
    folders: list[Path],
    out: Path,
    *,
    overwrite: bool = False,
    across_action_kinds: bool = False,
    bucket_by: tuple[str, ...] = (),
) -> dict[str, Any]:
    """Merge earlier evaluations on the same scenario and seeds into one report at `out`; `bucket_by` names
    the policies whose crashes make the difficulty buckets (default: the first policy).

    With `across_action_kinds`, reports whose policies act differently (meta-actions and continuous control)
    merge too, as long as the traffic, the seeds and the thresholds are the same.
    """
    import pandas as pd

    if len(folders) < 2:
        raise ReportError("compare needs at least two report folders")
    resolved = [Path(f).resolve() for f in folders]
    twice = sorted({str(f) for f, r in zip(folders, resolved) if resolved.count(r) > 1})
    if twice:
        raise ReportError(f"{', '.join(twice)} is named twice: compare each report once")
    summaries = []
    for folder in folders:
        if not (folder / "summary.json").is_file() or not (folder / "episodes.parquet").is_file():
            raise ReportError(f"{folder} is not a drive eval report (no summary.json / episodes.parquet)")
        summaries.append(read_json(folder / "summary.json", ReportError))
    first = summaries[0]
    same = lambda key, s: (
        (traffic_settings(s[key]) == traffic_settings(first[key]))
        if key == "scenario_config" and across_action_kinds
        else s.get(key) == first.get(key)
    )
    for folder, summary in zip(folders[1:], summaries[1:]):
        for key in ("scenario_config", "seeds", "metrics_config"):
            if not same(key, summary):
                raise ReportError(
                    f"{folder} and {folders[0]} differ in {key}: compare reports of the same scenario, seeds and thresholds"
                )
    check_not_an_input(out, list(folders), ReportError)
    # Episodes are read once the summaries agree and --out is not an input: a refusal then opens no Arrow reader,
    # whose threads can abort the process at exit (see drive.cli.main).
    tables = [pd.read_parquet(folder / "episodes.parquet") for folder in folders]
    identity = {"compared": [str(f) for f in folders], "across_action_kinds": across_action_kinds}
    run = open_run(
        out,
        "compare",
        identity,
        overwrite=overwrite,
        staged=True,
        marker="summary.json",
        inputs=tuple(folders),
        what="a report",
        error=ReportError,
    )
    work = run.work
    (work / "frames").mkdir(parents=True, exist_ok=True)
    (work / "videos").mkdir(exist_ok=True)
    parts: dict[str, dict[str, list[dict[str, Any]]]] = {}
    videos: dict[str, list[dict[str, Any]]] = {}
    specs: dict[str, str] = {}
    for folder, summary, table in zip(folders, summaries, tables):
        renames = {}
        for label in summary["policies"]:
            new = label
            while new in parts:
                new += "'"
            renames[label] = new
            parts[new] = {}
            specs[new] = summary.get("policy_specs", {}).get(label, label)
        records = table.replace({np.nan: None}).to_dict("records")
        for record in records:
            record["policy"] = renames[record["policy"]]
            parts[record["policy"]].setdefault(record["mode"], []).append(record)
        for label, items in summary.get("videos", {}).items():
            videos[renames[label]] = items
            for item in items:
                for key in ("mp4", "webm"):  # reports before H.264 MP4s also kept a WebM copy
                    if key in item and (folder / item[key]).is_file():
                        shutil.copy2(folder / item[key], work / item[key])
        for path in (folder / "frames").glob("*.npz"):
            label, _, seed = path.stem.rpartition("-")
            shutil.copy2(path, work / "frames" / f"{renames.get(label, label)}-{seed}.npz")
    # Gates judged the policies of one report: a merged one has none of its own.
    meta = {
        k: v
        for k, v in first.items()
        if k not in ("policies", "videos", "policy_specs", "elapsed_s", "gates")
    }
    meta["policy_specs"] = specs
    meta["compared"] = [str(f) for f in folders]
    if across_action_kinds:
        meta["scenario_configs"] = [s["scenario_config"] for s in summaries]
    thresholds: dict[str, Any] = {
        k: tuple(v) if isinstance(v, list) else v for k, v in first["metrics_config"].items()
    }
    metrics = MetricsConfig(**thresholds)
    try:
        summary = summarize_report(meta, parts, metrics, bucket_by=bucket_by or None)
    except ValueError as error:
        raise ReportError(f"--bucket-by: {error}") from None
    rows = [r for modes in parts.values() for mode_rows in modes.values() for r in mode_rows]
    write_report(work, summary, rows, videos)
    run.finish()
    return summary
