"""Error statistics, report.json and a self-contained report.html.

The page draws its plots as inline SVG made here from pre-binned numbers:
no plotting library to import, no PNG (so no zlib, see angtri/__init__),
a fraction of a second for a million observations, and it opens offline.
"""
import html
import math
import json
import sys
import time

import numpy as np
from numba import njit, prange

from .tracks import TRACK_REASONS
from .twoview import Status

# report.json names of discard reasons: two-view Status values, and the
# track-level reasons `tracks` defines (TRACK_REASONS)
REASONS = {int(Status.BEHIND): "behind_camera", int(Status.LARGE_ERROR): "large_error",
           int(Status.LOW_PARALLAX): "low_parallax", int(Status.DEGENERATE): "degenerate", **TRACK_REASONS}


def discarded(codes):
    """{reason: count} of the discard reasons present in `codes`."""
    counts = {name: int(np.sum(codes == code)) for code, name in REASONS.items()}
    return {k: v for k, v in counts.items() if v}


_BINS = 1 << 16
_MAGNITUDE = 0x7FFFFFFFFFFFFFFF


@njit(cache=True, nogil=True)
def _summary(v, counts):
    """(n, sum, max) of the finite values of v; counts[b] += 1 for each, b
    the leading 16 bits of its order-preserving integer key."""
    vi = v.view(np.int64)
    n, total, vmax = 0, 0.0, -np.inf
    for i in range(len(v)):
        x = v[i]
        if math.isfinite(x):
            n += 1
            total += x
            vmax = max(vmax, x)
            k = vi[i] ^ ((vi[i] >> 63) & _MAGNITUDE)
            counts[(k >> 48) + 32768] += 1
    return n, total, vmax


@njit(cache=True, nogil=True)
def _gather(v, slot, fill, out):
    """The finite values whose bin has a slot, grouped by slot (fill: each
    slot's next row in out)."""
    vi = v.view(np.int64)
    for i in range(len(v)):
        x = v[i]
        if math.isfinite(x):
            k = vi[i] ^ ((vi[i] >> 63) & _MAGNITUDE)
            s = slot[(k >> 48) + 32768]
            if s >= 0:
                out[fill[s]] = x
                fill[s] += 1


def stats(values, scale=1.0):
    """{mean, median, p90, max, n} of the finite values times `scale` (None
    when empty). Median and 90th percentile exact (linear interpolation, as
    numpy's), selected in a histogram of the values' leading bits: one pass
    counts, a second gathers the bins that hold the ranks wanted, and only
    those are partitioned (10 M values: 0.08 s, numpy's percentiles 0.43 s)."""
    v = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    counts = np.zeros(_BINS, np.int64)
    n, total, vmax = _summary(v, counts)
    if n == 0:
        return {"mean": None, "median": None, "p90": None, "max": None, "n": 0}
    h = 0.9 * (n - 1)
    lo = int(np.floor(h))
    value = _ranked(v, counts, {(n - 1) // 2, n // 2, lo, min(n - 1, lo + 1)})
    p90 = value[lo] + (h - lo) * (value[min(n - 1, lo + 1)] - value[lo])
    return {"mean": total / n * scale, "median": 0.5 * (value[(n - 1) // 2] + value[n // 2]) * scale,
            "p90": float(p90) * scale, "max": vmax * scale, "n": int(n)}


def quantile(values, q):
    """The q-quantile (0 <= q <= 1) of the finite values, linear
    interpolation as numpy's (to rounding), selected as in `stats`; None
    when there are none."""
    v = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    counts = np.zeros(_BINS, np.int64)
    n, _, _ = _summary(v, counts)
    if n == 0:
        return None
    h = q * (n - 1)
    lo = min(int(np.floor(h)), n - 1)
    value = _ranked(v, counts, {lo, min(n - 1, lo + 1)})
    return float(value[lo] + (h - lo) * (value[min(n - 1, lo + 1)] - value[lo]))


def _ranked(v, counts, ranks):
    """{rank: value} of the finite values of v in ascending order, for the
    0-based `ranks`, given their leading-bit histogram `counts`."""
    ranks = sorted(ranks)
    cum = np.cumsum(counts)
    bins = np.unique(np.searchsorted(cum, ranks, side="right"))   # the bin of each rank
    slot = np.full(_BINS, -1, np.int64)
    slot[bins] = np.arange(len(bins))
    start = np.concatenate([[0], np.cumsum(counts[bins])]).astype(np.int64)
    out = np.empty(int(start[-1]))
    _gather(v, slot, start[:-1].copy(), out)
    value = {}
    for s, b in enumerate(bins):
        part, before = out[start[s]:start[s + 1]], int(cum[b] - counts[b])
        local = [r - before for r in ranks if before <= r < before + len(part)]
        part.partition(local)
        value.update({r + before: float(part[r]) for r in local})
    return value


def options_in_degrees(options):
    """A command's options as a report shows them: angles (radians in the
    API: max_error, min_parallax) in degrees, as *_deg."""
    out = {}
    for k, v in options.items():
        if k in ("max_error", "min_parallax"):
            out[f"{k}_deg"] = None if v is None else round(math.degrees(v), 12)
        else:
            out[k] = v
    return out


def run_info(options):
    """The run as a report records it: tool, version, date, command line, options."""
    from . import __version__
    return {"tool": "angtri", "version": __version__,
            "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command_line": " ".join(sys.argv) if sys.argv and sys.argv[0] else None,
            "options": options}


def write_json(path, report):
    with open(path, "w") as f:
        json.dump(report, f, indent=2)
        f.write("\n")


# --- SVG plots --------------------------------------------------------------------

_W, _H, _L, _R, _T, _B = 520, 262, 58, 14, 28, 54   # size and margins (px)
_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd")


def _esc(s):
    return html.escape(str(s))


def _ticks(lo, hi, n=5):
    if not hi > lo:
        hi = lo + 1
    step = 10 ** np.floor(np.log10((hi - lo) / n))
    for m in (1, 2, 5, 10):
        if (hi - lo) / (step * m) <= n:
            step *= m
            break
    return np.arange(np.ceil(lo / step) * step, hi + step / 2, step)


def _fmt_tick(v):
    return f"{v:.4g}"


def _frame(title, xlabel, ylabel, xlim, ylim, body, note=None, xticks=None):
    (x0, x1), (y0, y1) = xlim, ylim
    pw, ph = _W - _L - _R, _H - _T - _B
    X = lambda v: _L + (v - x0) / (x1 - x0) * pw  # noqa: E731
    Y = lambda v: _T + ph - (v - y0) / (y1 - y0) * ph  # noqa: E731
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{_W}" height="{_H}" '
           f'viewBox="0 0 {_W} {_H}" font-family="sans-serif" font-size="11">',
           f'<text x="{_W / 2}" y="16" text-anchor="middle" font-size="13" font-weight="bold">{_esc(title)}</text>',
           f'<rect x="{_L}" y="{_T}" width="{pw}" height="{ph}" fill="none" stroke="#999"/>']
    for v in (_ticks(x0, x1) if xticks is None else xticks):
        if x0 <= v <= x1:
            out.append(f'<line x1="{X(v):.1f}" y1="{_T + ph}" x2="{X(v):.1f}" y2="{_T + ph + 4}" stroke="#666"/>'
                       f'<text x="{X(v):.1f}" y="{_T + ph + 15}" text-anchor="middle">{_fmt_tick(v)}</text>')
    for v in _ticks(y0, y1):
        if y0 <= v <= y1:
            out.append(f'<line x1="{_L - 4}" y1="{Y(v):.1f}" x2="{_L}" y2="{Y(v):.1f}" stroke="#666"/>'
                       f'<text x="{_L - 6}" y="{Y(v) + 4:.1f}" text-anchor="end">{_fmt_tick(v)}</text>')
    out.append(f'<text x="{_L + pw / 2}" y="{_T + ph + 29}" text-anchor="middle">{_esc(xlabel)}</text>')
    out.append(f'<text transform="translate(13,{_T + ph / 2}) rotate(-90)" text-anchor="middle">{_esc(ylabel)}</text>')
    out.extend(body(X, Y))
    if note:
        out.append(f'<text x="{_W - _R}" y="{_H - 6}" text-anchor="end" fill="#666" '
                   f'font-size="10">{_esc(note)}</text>')
    out.append("</svg>")
    return "".join(out)


def _legend(labels, kinds=None):
    def body(X, Y):
        out = []
        for i, lab in enumerate(labels):
            y = _T + 12 + 14 * i
            out.append(f'<line x1="{_W - _R - 130}" y1="{y - 4}" x2="{_W - _R - 112}" y2="{y - 4}" '
                       f'stroke="{_COLOURS[i % 4]}" stroke-width="2"/>'
                       f'<text x="{_W - _R - 108}" y="{y}">{_esc(lab)}</text>')
        return out
    return body


@njit(cache=True, nogil=True)
def _finite_range(v):
    """(number of finite values, their min, their max) in one pass."""
    n, lo, hi = 0, np.inf, -np.inf
    for x in v:
        if np.isfinite(x):
            n += 1
            lo = min(lo, x)
            hi = max(hi, x)
    return n, lo, hi


@njit(cache=True, nogil=True)
def _counts(v, edges):
    """Histogram of the finite values of v over equal-width `edges`, values
    outside clipped into the first or last bin (one pass, no copies)."""
    nb = len(edges) - 1
    lo, hi = edges[0], edges[-1]
    out = np.zeros(nb, np.int64)
    scale = nb / (hi - lo)
    for x in v:
        if not np.isfinite(x):
            continue
        i = int((min(max(x, lo), hi) - lo) * scale)
        i = min(max(i, 0), nb - 1)
        if i > 0 and x < edges[i]:   # rounding at a bin edge, as numpy corrects it
            i -= 1
        elif i < nb - 1 and x >= edges[i + 1]:
            i += 1
        out[i] += 1
    return out


def hist_svg(series, title, xlabel, integer=False, clip_percentile=99.5):
    """Histogram of one or more (label, values) series, drawn as outlines so
    that overlapping series all stay visible. Values beyond the
    `clip_percentile` of the data go into the last bin, and the plot says so.
    `integer`: one bin per whole number (track lengths). Beyond a million
    values the clipping percentile is taken on an even subsample of them."""
    arrays = [(lab, np.ascontiguousarray(v, dtype=np.float64)) for lab, v in series]
    ranges = [_finite_range(v) for _, v in arrays]
    total = sum(n for n, _, _ in ranges)
    if total == 0:
        return empty_svg(title, "no values")
    vmin = min(lo for n, lo, _ in ranges if n)
    vmax = max(hi for n, _, hi in ranges if n)
    step = -(-sum(len(v) for _, v in arrays) // 1_000_000)
    clip = quantile(np.concatenate([v[::step] for _, v in arrays]), clip_percentile / 100)
    clip = vmax if clip is None else clip   # no finite value in the subsample
    note = None
    if integer:
        lo, hi = int(vmin), int(vmax)
        if hi - lo > 80:
            hi = int(clip)
            note = f"values above {hi} counted at {hi} ({clip_percentile}th percentile)"
        edges = np.arange(lo - 0.5, hi + 1.5)
    else:
        lo = min(0.0, vmin)
        hi = clip
        if hi < vmax:
            note = f"values above {hi:.3g} counted in the last bin ({clip_percentile}th percentile)"
        if not hi > lo:
            hi = lo + 1.0
        edges = np.linspace(lo, hi, 61)
    counts = [_counts(v, edges) for _, v in arrays]
    finite = arrays
    top = max(int(c.max()) for c in counts) or 1

    def body(X, Y):
        out = []
        for i, c in enumerate(counts):
            pts = [(X(edges[0]), Y(0))]
            for k, n in enumerate(c):
                pts += [(X(edges[k]), Y(n)), (X(edges[k + 1]), Y(n))]
            pts.append((X(edges[-1]), Y(0)))
            d = " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)
            fill = _COLOURS[i % 4] if len(counts) == 1 else "none"
            out.append(f'<polyline points="{d}" fill="{fill}" fill-opacity="0.35" '
                       f'stroke="{_COLOURS[i % 4]}" stroke-width="1.5"/>')
        if len(counts) > 1:
            out += _legend([lab for lab, _ in finite])(X, Y)
        return out
    xticks = None
    if integer and edges[-1] - edges[0] <= 20:
        xticks = np.arange(edges[0] + 0.5, edges[-1])
    return _frame(title, xlabel, "count", (edges[0], edges[-1]), (0, top * 1.08), body, note, xticks)


def bars_svg(counts, title, empty="nothing"):
    """Bar chart of {category: count}; says so when every count is zero."""
    counts = {k: int(v) for k, v in counts.items() if v}
    if not counts:
        return empty_svg(title, empty)
    names = list(counts)
    top = max(counts.values())

    def body(X, Y):
        out = []
        w = 0.6
        for i, k in enumerate(names):
            x0, x1 = X(i - w / 2), X(i + w / 2)
            out.append(f'<rect x="{x0:.1f}" y="{Y(counts[k]):.1f}" width="{x1 - x0:.1f}" '
                       f'height="{Y(0) - Y(counts[k]):.1f}" fill="#d62728"/>'
                       f'<text x="{X(i):.1f}" y="{Y(counts[k]) - 3:.1f}" text-anchor="middle">{counts[k]}</text>'
                       f'<text x="{X(i):.1f}" y="{_H - _B + 15}" text-anchor="middle">{_esc(k)}</text>')
        return out
    return _frame(title, "", "count", (-0.6, len(names) - 0.4), (0, top * 1.15), body, xticks=[])


def empty_svg(title, text):
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{_W}" height="{_H}" font-family="sans-serif">'
            f'<text x="{_W / 2}" y="16" text-anchor="middle" font-size="13" font-weight="bold">{_esc(title)}</text>'
            f'<text x="{_W / 2}" y="{_H / 2}" text-anchor="middle" font-size="14" fill="#666">{_esc(text)}</text></svg>')


def _colour(v, lo, hi):
    """Blue (low) to red (high), a fixed ramp."""
    s = np.clip((v - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
    r = (40 + 215 * s).astype(int)
    g = (90 + 120 * (1 - np.abs(2 * s - 1))).astype(int)
    b = (230 - 200 * s).astype(int)
    return [f"#{a:02x}{c:02x}{d:02x}" for a, c, d in zip(r.tolist(), g.tolist(), b.tolist())]


def scatter_svg(x, y, title, xlabel, ylabel, colour=None, colour_label=None, max_points=3000,
                logy=False, equal=False):
    """Scatter of up to `max_points` (a fixed random subsample, said on the
    plot), optionally coloured by `colour` (clipped at its 2nd/98th
    percentiles). `equal`: one scale on both axes (map views)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    if logy:
        ok &= y > 0
    c = None if colour is None else np.asarray(colour, float)
    if c is not None:
        ok &= np.isfinite(c)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return empty_svg(title, "no values")
    notes = []
    if idx.size > max_points:
        idx = np.sort(np.random.default_rng(0).choice(idx, max_points, replace=False))
        notes.append(f"{max_points} of {int(ok.sum())} points shown")
    x, y = x[idx], (np.log10(y[idx]) if logy else y[idx])
    xl = tuple(np.percentile(x, [0.5, 99.5]))
    yl = tuple(np.percentile(y, [0.5, 99.5]))
    if equal:
        half = max(xl[1] - xl[0], yl[1] - yl[0]) / 2 or 1.0
        cx, cy = sum(xl) / 2, sum(yl) / 2
        xl, yl = (cx - half * 1.9, cx + half * 1.9), (cy - half, cy + half)
    pad = lambda a: (a[0] - 0.03 * (a[1] - a[0] or 1), a[1] + 0.03 * (a[1] - a[0] or 1))  # noqa: E731
    xl, yl = pad(xl), pad(yl)
    cols = ["#1f77b4"] * len(x)
    if c is not None:
        lo, hi = np.percentile(c[idx], [2, 98])
        cols = _colour(c[idx], lo, hi)
        notes.append(f"colour: {colour_label} {lo:.3g} (blue) to {hi:.3g} (red)")

    def body(X, Y):   # positions as whole arrays, formatted from Python floats
        k = np.flatnonzero((xl[0] <= x) & (x <= xl[1]) & (yl[0] <= y) & (y <= yl[1]))
        return [f'<circle cx="{a:.1f}" cy="{b:.1f}" r="1.6" fill="{c}"/>'
                for a, b, c in zip(X(x[k]).tolist(), Y(y[k]).tolist(), [cols[i] for i in k.tolist()])]
    return _frame(title, xlabel, ("log10 " if logy else "") + ylabel, xl, yl, body, "; ".join(notes))


@njit(cache=True, parallel=True)
def _mean_depths(X, ptr, image, rows, C, out):
    for k in prange(len(ptr) - 1):
        s, n = 0.0, 0
        for o in range(ptr[k], ptr[k + 1]):
            if rows[o]:
                j = image[o]
                s += math.sqrt((X[k, 0] - C[j, 0]) ** 2 + (X[k, 1] - C[j, 1]) ** 2 + (X[k, 2] - C[j, 2]) ** 2)
                n += 1
        out[k] = s / n if n else np.nan


def mean_depths(scene, X, rows):
    """(T,) each track's mean distance from the cameras of its observations
    `rows` (bool (M,)) to its point X (T, 3); NaN without such rows."""
    out = np.empty(scene.num_points)
    _mean_depths(np.ascontiguousarray(X, np.float64), scene.track_ptr, scene.track_image, rows,
                 np.ascontiguousarray(scene.centres), out)
    return out


@njit(cache=True)
def _per_image_sums(idx, inlier, rep, ang, n, k, se, ne, sa, na):
    """Per image: observations, inliers, and the sum and count of the
    inliers' finite reprojection and angular errors."""
    for m in range(len(idx)):
        i = idx[m]
        n[i] += 1
        if inlier[m]:
            k[i] += 1
            if math.isfinite(rep[m]):
                se[i] += rep[m]
                ne[i] += 1
            if math.isfinite(ang[m]):
                sa[i] += ang[m]
                na[i] += 1


def per_image_table(scene, inlier, rep_err, ang_err):
    """(heading, header, rows) of the per-image table of a scene's
    observations: name, observations, kept, dropped, mean reprojection
    (px) and angular (deg) error of the kept ones; worst first."""
    I = scene.num_images
    n, k, ne, na = (np.zeros(I, np.int64) for _ in range(4))
    se, sa = np.zeros(I), np.zeros(I)
    _per_image_sums(scene.track_image, inlier, rep_err, ang_err, n, k, se, ne, sa, na)
    with np.errstate(invalid="ignore", divide="ignore"):
        me, ma = se / ne, np.degrees(sa / na)
    rows = [(scene.names[i], int(n[i]), int(k[i]), int(n[i] - k[i]), float(me[i]), float(ma[i]))
            for i in np.flatnonzero(n)]
    rows.sort(key=lambda x: -x[4] if np.isfinite(x[4]) else 0)
    return ("Per image (worst mean reprojection error first)",
            ("image", "observations", "kept", "dropped", "mean reproj. px", "mean angular °"),
            [(a, o, b, d, f"{e:.3f}", f"{g:.4f}") for a, o, b, d, e, g in rows])


# --- the page ------------------------------------------------------------------------

def _table(rows):
    cells = "".join(f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>" for k, v in rows)
    return f"<table>{cells}</table>"


def _grid(header, rows):
    head = "".join(f"<th>{_esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_esc(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table class='grid'><tr>{head}</tr>{body}</table>"


def _fmt(s, unit):
    if not s or s.get("mean") is None:
        return "n/a"
    return f"mean {s['mean']:.3g} · median {s['median']:.3g} · p90 {s['p90']:.3g} · max {s['max']:.3g} {unit}"


def run_rows(run):
    opts = ", ".join(f"{k}={v}" for k, v in run["options"].items())
    return [("tool", f"angtri {run['version']}"), ("date", run["date"]),
            ("command line", run["command_line"] or "(Python API)"), ("options", opts)]


def write_html(path, title, summary_rows, stat_rows, figures, tables=(), extra_images=(), run=None, view=""):
    """One self-contained page: run, summary, the 3-D view (`view`, an HTML
    fragment of `view3d.cloud_view`), statistics, SVG figures, tables
    (heading, header, rows) and JPEG images (base64)."""
    imgs = "".join(f'<img src="data:image/jpeg;base64,{b}" alt="{_esc(alt)}">' for alt, b in extra_images)
    stat_table = _table([(k, _fmt(s, u)) for k, s, u in stat_rows])
    run_html = f"<h2>Run</h2>{_table(run_rows(run))}" if run else ""
    tables_html = "".join(f"<h2>{_esc(h)}</h2>{_grid(head, rows)}" for h, head, rows in tables)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{_esc(title)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}table{{border-collapse:collapse;margin:1em 0}}
th,td{{border:1px solid #ccc;padding:4px 10px;text-align:left}}th{{background:#f4f4f4}}
table.grid td{{text-align:right}}svg{{margin:6px;border:1px solid #eee;background:#fff}}
img{{margin:6px;border:1px solid #eee;max-width:100%}}</style></head><body>
<h1>{_esc(title)}</h1>{('<h2>Cloud and cameras</h2>' + view) if view else ''}{run_html}<h2>Summary</h2>{_table(summary_rows)}<h2>Errors</h2>{stat_table}
{('<h2>Images</h2><div>' + imgs + '</div>') if imgs else ''}
<h2>Plots</h2><div>{''.join(figures)}</div>{tables_html}</body></html>"""
    with open(path, "w") as f:
        f.write(page)
