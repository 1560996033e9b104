"""`angtri evaluate`: the paper's evaluation (Sec. 9, Tables 2 and 3, Fig. 5) as compute -> result -> outputs.

    result = compute(quick=True)          # an Evaluation
    with export.atomic_dir("out") as tmp:
        write(result, tmp)                # evaluation.json, table2.md, table3.md, fig5.svg
"""
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import export, report, synthetic
from ..control import Stage
from ..evaluate import (CRITERIA, DISTANCES, METHODS, OURS, OWN_CRITERION, PAPER_SPEED, PAPER_TABLE2, SIGMAS, TIE,
                        Problems, Tally, evaluate_problems, fountain_problems, merton_problems, speed,
                        synthetic_clouds)


@dataclass(frozen=True)
class Evaluation:
    """summary: evaluation.json's content; rel3d {method: (N,) relative 3D
    errors} and keep (N,) the points above the 5% lowest parallax, for Fig. 5."""
    summary: dict
    rel3d: dict
    keep: np.ndarray


def compute(*, quick=False, realdata=None, seed=0, progress=None, cancelled=None) -> Evaluation:
    """The synthetic protocol (2,500 points per cloud, 850 with `quick`),
    the real scenes found under `realdata` (None: none), and the speed run."""
    per_cloud = 850 if quick else 2500
    clouds = list(synthetic_clouds(per_cloud, seed))
    tally = Tally()
    rel3d = {m: [] for m in METHODS}
    parallax = []
    t0 = time.perf_counter()
    stage = Stage(progress, cancelled, "synthetic clouds", len(clouds))
    for config, d, sigma, P in clouds:
        pts = evaluate_problems(P, tally, tag=f"{config} d={d:g} sigma={sigma:g}")
        centre = 0.5 * sum(-R.T @ t for R, t in P.poses)
        scale = np.linalg.norm(P.X - centre, axis=1)
        for m in METHODS:
            rel3d[m].append(np.linalg.norm(pts[m] - P.X, axis=1) / scale)
        r0, r1 = P.f0 @ P.poses[0][0], P.f1 @ P.poses[1][0]   # observed rays, world frame
        parallax.append(np.arctan2(np.linalg.norm(np.cross(r0, r1), axis=1), (r0 * r1).sum(1)))
        stage.step()
    t_syn = time.perf_counter() - t0
    rel3d = {m: np.concatenate(v) for m, v in rel3d.items()}
    parallax = np.concatenate(parallax)

    real = {}
    if realdata is not None and Path(realdata).is_dir():
        Stage(progress, cancelled, "real scenes", 1)
        sets = []
        merton = Path(realdata) / "oxford_merton_college_I"
        if merton.is_dir():
            sets += merton_problems(merton)
        fountain = Path(realdata) / "strecha_fountain-P11"
        if fountain.is_dir():
            sets += fountain_problems(fountain)
        for name, P in sets:
            tr = Tally()
            evaluate_problems(P, tr, tag=name)
            real[name] = {"problems": tr.n, "optimality": tr.percent(),
                          "not_lowest_in_own_criterion": {m: len(v) for m, v in tr.misses.items()}}

    Stage(progress, cancelled, "speed", 1)
    rng = np.random.default_rng(seed + 1)
    n_speed = 100_000 if quick else 400_000
    sp = [synthetic.paper_problem(c, n_speed // 3, 4.0, 1.0, rng) for c in synthetic.CONFIGS]
    P = Problems(np.concatenate([p["u0"] for p in sp]), np.concatenate([p["u1"] for p in sp]), synthetic.K,
                 *sp[0]["poses"])
    speeds = speed(P, cancelled=cancelled)

    keep = parallax >= np.percentile(parallax, 5)
    summary = {
        "problems": tally.n,
        "protocol": {"points_per_cloud": per_cloud, "distances": DISTANCES, "sigmas_px": SIGMAS,
                     "configs": list(synthetic.CONFIGS), "image": [synthetic.SIZE, synthetic.SIZE],
                     "focal_px": synthetic.F, "pose_jitter": 0.01, "seed": seed},
        "methods": list(METHODS),
        "tie_relative": TIE,
        "optimality": tally.percent(),
        "not_lowest_in_own_criterion": {m: v[:50] for m, v in tally.misses.items()},
        "speed": speeds,
        "relative_speed": {m: s / speeds["midpoint"] for m, s in speeds.items()},
        "paper": {"speed": PAPER_SPEED,
                  "relative_speed": {m: s / PAPER_SPEED["midpoint"] for m, s in PAPER_SPEED.items()},
                  "table2": PAPER_TABLE2},
        "accuracy": {m: {"median_rel_3d_error": float(np.nanmedian(v)),
                         "median_rel_3d_error_after_discarding_5pct_lowest_parallax":
                             float(np.nanmedian(v[keep]))} for m, v in rel3d.items()},
        "real": real,
        "timing_s": {"synthetic": t_syn},
    }
    return Evaluation(summary, rel3d, keep)


def write(result: Evaluation, folder, *, cancelled=None):
    folder = Path(folder)
    r = result.summary
    (folder / "evaluation.json").write_text(json.dumps(r, indent=2) + "\n")
    (folder / "table2.md").write_text(table2_md(r))
    (folder / "table3.md").write_text(table3_md(r))
    (folder / "fig5.svg").write_text(fig5_svg(result.rel3d, result.keep))


def summary(result: Evaluation):
    r = result.summary
    lines = [f"{r['problems']:,} synthetic problems; real: {', '.join(r['real']) or 'none found'}"]
    for m in OURS:
        c = OWN_CRITERION[m]
        lines.append(f"  {m:<5} lowest in {c:<11} on {r['optimality'][c][m]:.4f}% of problems")
    lines.append("  speed (M points/s, one thread): " + ", ".join(f"{m} {v / 1e6:.2f}" for m, v in r["speed"].items()))
    return lines


def main(*, output, overwrite=False, progress=None, cancelled=None, **options) -> Evaluation:
    export.check_target(output, overwrite)
    result = compute(progress=progress, cancelled=cancelled, **options)
    with export.atomic_dir(output, overwrite, cancelled=cancelled) as tmp:
        write(result, tmp, cancelled=cancelled)
    return result


LABELS = {"theta_l1": "θ0 + θ1", "theta_l2": "θ0² + θ1²", "sin2_l2": "sin²θ0 + sin²θ1",
          "theta_linf": "max(θ0, θ1)", "pixel_l1": "d0 + d1", "pixel_l2": "d0² + d1²",
          "pixel_linf": "max(d0, d1)"}


def table2_md(r):
    head = "| criterion | " + " | ".join(METHODS) + " |\n|---|" + "---|" * len(METHODS) + "\n"

    def rows(opt):
        return "".join(f"| {LABELS[c]} | " + " | ".join(_pct(opt[c][m]) for m in METHODS) + " |\n"
                       for c in CRITERIA)
    out = (f"# Table 2: percentage of problems on which each method is lowest\n\n"
           f"Synthetic protocol of Sec. 9, {r['problems']:,} problems; ties within "
           f"{r['tie_relative']:g} relative count for every tied method, so rows can sum "
           f"past 100%. θ: angular error of each ray to the returned point, d: pixel error.\n\n"
           + head + rows(r["optimality"]))
    for name, d in r["real"].items():
        out += f"\n## {name} ({d['problems']:,} problems)\n\n" + head + rows(d["optimality"])
    out += ("\nPaper (all datasets): θ0+θ1: L1 ang 100%; θ0²+θ1²: L2 ang 99.9999%; "
            "sin²: L2 ang 100%; max θ: L∞ ang 100%; d0+d1: HS L1 70.84%, L1 ang 29.16%; "
            "d0²+d1²: HS L2 23.14%, Lindstrom 76.86%.\n")
    return out


def _pct(v):
    return "-" if v == 0 else (f"{v:.4f}%" if v < 99.99 or v == 100 else f"{v:.6f}%")


def table3_md(r):
    out = ("# Table 3: speed (points per second, one thread, same points)\n\n"
           "| method | points/s | relative to midpoint | paper points/s | paper relative |\n"
           "|---|---|---|---|---|\n")
    for m in METHODS:
        s, rel = r["speed"][m], r["relative_speed"][m]
        ps = r["paper"]["speed"].get(m)
        pr = r["paper"]["relative_speed"].get(m)
        out += (f"| {m} | {_si(s)} | {rel:.3f} | {_si(ps) if ps else '-'} | "
                f"{f'{pr:.3f}' if pr else '-'} |\n")
    out += ("\nEvery method from pixels and world poses to world points, best of 3 interleaved "
            "rounds. Ours and midpoint: angtri.triangulate_world (numba kernels, discard rules off; "
            "the world-frame conversion costs about as much as the midpoint kernel itself, which is "
            "why midpoint leads by less than in the paper); dlt: cv2.triangulatePoints; hs_l2: "
            "cv2.correctMatches + intersection; lindstrom: numpy niter2 + intersection. `make bench` "
            "times the bare kernels. Paper: C++ on an i7-4810MQ (lindstrom: 2 iterations).\n")
    return out


def _si(v):
    return f"{v / 1e6:.2f} M" if v >= 1e6 else f"{v / 1e3:.0f} K"


def fig5_svg(rel3d, keep):
    """Fig. 5 as two SVG histograms of log10 of the relative 3D error, all
    points and after discarding the 5% with the lowest parallax."""
    out = []
    for sel, title in ((slice(None), "all points"), (keep, "without the 5% lowest parallax")):
        series = [(m, np.log10(np.clip(v[sel], 1e-6, 10))) for m, v in rel3d.items()]
        out.append(report.hist_svg(series, f"3D error relative to distance: {title}",
                                   "log10 |X - X_true| / |X_true - baseline centre|", clip_percentile=100))
    return ('<svg xmlns="http://www.w3.org/2000/svg" width="520" height="524">'
            + "".join(f'<g transform="translate(0,{262 * i})">{s}</g>' for i, s in enumerate(out)) + "</svg>")
