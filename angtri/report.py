"""Error statistics, report.json and a self-contained report.html."""
import base64
import html
import io
import json

import numpy as np

from .triangulate import Status

# report.json names of discard reasons (Status values; -1: a track too short)
REASONS = {int(Status.BEHIND): "behind_camera", int(Status.LARGE_ERROR): "large_error",
           int(Status.LOW_PARALLAX): "low_parallax", int(Status.DEGENERATE): "degenerate",
           -1: "too_short"}


def discarded(codes):
    """{reason: count} of the discard reasons present in `codes`."""
    counts = {name: int(np.sum(codes == code)) for code, name in REASONS.items()}
    return {k: v for k, v in counts.items() if v}


def stats(values):
    """{mean, median, p90, max, n} of the finite values (None when empty)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"mean": None, "median": None, "p90": None, "max": None, "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)),
            "p90": float(np.percentile(v, 90)), "max": float(v.max()), "n": int(v.size)}


def write_json(path, report):
    with open(path, "w") as f:
        json.dump(report, f, indent=2)
        f.write("\n")


def _png(fig):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    return base64.b64encode(buf.getvalue()).decode()


def _hist(ax, series, title, xlabel, log=False):
    finite = [np.asarray(v)[np.isfinite(v)] for _, v in series]
    hi = max((np.percentile(v, 99.5) for v in finite if v.size), default=1.0) or 1.0
    bins = np.linspace(0, hi, 60)
    for (label, _), v in zip(series, finite):
        ax.hist(np.clip(v, 0, hi), bins=bins, alpha=0.55, label=label)
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    if log:
        ax.set_yscale("log")
    if len(series) > 1:
        ax.legend()


def figures(plots):
    """plots: list of (title, xlabel, [(label, values), ...]) or
    (title, None, {category: count}) for a bar chart. Returns base64 PNGs."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = []
    for title, xlabel, data in plots:
        fig, ax = plt.subplots(figsize=(5.5, 3.2))
        if isinstance(data, dict):
            ax.bar(list(data), list(data.values()), color="tab:red")
            ax.set_title(title)
            ax.tick_params(axis="x", rotation=20)
        else:
            _hist(ax, data, title, xlabel)
        out.append(_png(fig))
        plt.close(fig)
    return out


def _table(rows):
    cells = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
                    for k, v in rows)
    return f"<table>{cells}</table>"


def _fmt(s, unit):
    if not s or s.get("mean") is None:
        return "n/a"
    return f"mean {s['mean']:.3g} · median {s['median']:.3g} · p90 {s['p90']:.3g} · max {s['max']:.3g} {unit}"


def write_html(path, title, summary_rows, stat_rows, plots, extra_images=()):
    """One self-contained page: summary table, statistics, embedded plots."""
    imgs = "".join(f'<img src="data:image/png;base64,{b}">' for b in list(extra_images) + figures(plots))
    stat_table = _table([(k, _fmt(s, u)) for k, s, u in stat_rows])
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}table{{border-collapse:collapse;margin:1em 0}}
th,td{{border:1px solid #ccc;padding:4px 10px;text-align:left}}th{{background:#f4f4f4}}
img{{margin:6px;border:1px solid #eee;max-width:100%}}</style></head><body>
<h1>{html.escape(title)}</h1><h2>Summary</h2>{_table(summary_rows)}<h2>Errors</h2>{stat_table}
<h2>Plots</h2><div>{imgs}</div></body></html>"""
    with open(path, "w") as f:
        f.write(page)
