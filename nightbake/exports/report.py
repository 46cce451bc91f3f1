"""The EN 13201 report as files: ``report.md``, a self-contained ``report.html`` and ``roads.csv``.

A city summary (how many roads meet their class, the worst, which fail because of the buildings'
shadows) and one page per road: a map of its grid points coloured by maintained illuminance with the
lamps that light it, its figures with and without the buildings' shadows, and its verdict.
"""

from __future__ import annotations

import base64
import collections
import csv
import html
import io
from pathlib import Path

import numpy as np

from nightbake.core.imageio import atomic_path, write_text
from nightbake.stages.report import RoadResult

SHADOWED = 0.5  # a point the buildings' shadows take at least half the light from is marked as shadowed
CSV_COLUMNS = ["road", "name", "kind", "class", "width_m", "lanes", "points", "points_under_buildings", "fields",
               "spacing_m", "E_avg", "E_min", "U0", "E_avg_unoccluded", "E_min_unoccluded", "U0_unoccluded",
               "meets", "verdict", "verdict_unoccluded", "shadow_failure", "lamps"]
METHOD = ("Grids after EN 13201-3: fields between consecutive luminaires (the lamps within 6 m of a road's "
          "edge), N = 10 points along for S ≤ 30 m, else D ≤ 3 m, the first at D/2; three points per lane at "
          "W_L/6, W_L/2, 5 W_L/6 across a carriageway, points ≤ 1.5 m apart (n ≥ 3) across footways and areas. "
          "E is the luminaires' direct light evaluated exactly at each point (E = I cos θ / d², the lamp's "
          "own photometry) with the buildings' shadows; *unoccluded* is the same without them (the aerial "
          "map L). Maintained values: × the maintenance factor. Classes after EN 13201-2 (P: Ē and E_min, "
          "Ē ≤ 1.5 × the class; C: Ē and U0 ≥ 0.40). Luminance classes (M) are not computed.")


def _figure(r: RoadResult, lamp_xy: dict[str, np.ndarray]) -> bytes:
    """PNG: the road's grid points coloured by maintained lux, those in the buildings' shadow outlined, and
    the lamps that light it — a line road drawn straight in its own frame (along, across), an area in plan."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st, e, area = r.grid.st, r.e, r.road.is_area
    ok = np.isfinite(e)
    fig, ax = plt.subplots(figsize=(7.5, 2.6 if not area else 4.0), dpi=100)
    sc = ax.scatter(st[ok, 0], st[ok, 1], c=e[ok], s=18, marker="s", cmap="inferno", vmin=0,
                    vmax=max(float(np.nanmax(e)) if ok.any() else 1.0, 1e-6), edgecolors="none")
    if (~ok).any():
        ax.scatter(st[~ok, 0], st[~ok, 1], marker="x", s=10, c="grey", linewidths=0.6, label="under a building")
    shade = ok & (np.nan_to_num(e) < SHADOWED * np.nan_to_num(r.e_free))
    if shade.any():
        ax.scatter(st[shade, 0], st[shade, 1], marker="s", s=30, facecolors="none", edgecolors="#39d98a",
                   linewidths=0.7, label="buildings' shadow")
    if r.lamps:
        xy = r.grid.frame(r.road, np.array([lamp_xy[i] for i in r.lamps]))
        ax.scatter(xy[:, 0], xy[:, 1], marker="*", s=80, c="#7fd4ff", edgecolors="k", linewidths=0.4, label="lamps")
    if not area:
        for cut in np.cumsum(r.grid.spacings)[:-1]:  # the field boundaries: the luminaires' positions
            ax.axvline(cut, color="#4a90d9", lw=0.6, alpha=0.5)
        half = r.road.width / 2
        ax.axhspan(-half, half, color="#1c1c24", zorder=-1)
    fig.colorbar(sc, ax=ax, label="maintained E, lux", shrink=0.9)
    if area:
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("along the road, m" if not area else "x, m (local)")
    ax.set_ylabel("across, m (left +)" if not area else "y, m")
    if r.lamps or (~ok).any() or shade.any():
        ax.legend(loc="upper right", fontsize=7, framealpha=0.6)
    ax.set_facecolor("#101014")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _row(k: int, r: RoadResult) -> dict:
    (a, m, u), (af, mf, uf) = r.figures(), r.figures(free=True)
    ok, verdict = r.verdict()
    return {"road": k, "name": r.road.name, "kind": r.road.kind, "class": r.road.cls or "",
            "width_m": round(r.road.width, 2), "lanes": r.road.lanes or "", "points": len(r.e),
            "points_under_buildings": int((~np.isfinite(r.e)).sum()), "fields": len(r.grid.spacings),
            "spacing_m": round(float(np.mean(r.grid.spacings)), 2), "E_avg": round(a, 3), "E_min": round(m, 3),
            "U0": round(u, 3), "E_avg_unoccluded": round(af, 3), "E_min_unoccluded": round(mf, 3),
            "U0_unoccluded": round(uf, 3), "meets": "" if ok is None else ok, "verdict": verdict,
            "verdict_unoccluded": r.verdict(free=True)[1], "shadow_failure": r.shadowed_failure,
            "lamps": " ".join(r.lamps)}


def summary(results: list[RoadResult]) -> list[str]:
    """The city in sentences: roads meeting their class, failures the buildings cause, the worst roads."""
    classed = [r for r in results if r.verdict()[0] is not None]
    free = [r for r in results if r.road.cls is None]
    unlit = sum(1 for r in results if r.figures()[0] < 0.1)
    lines = [f"{len(results)} roads; {unlit} of them get less than 0.1 lx on average from the scene's lamps."]
    if classed:
        met = sum(1 for r in classed if r.verdict()[0])
        shadowed = sum(1 for r in classed if r.shadowed_failure)
        lines.append(f"{len(classed)} have an illuminance class: **{met} meet it**, {len(classed) - met} fail; "
                     f"{shadowed} of the failures are the buildings' shadows (they would meet their class under "
                     "the unoccluded light).")
    if free:
        best = collections.Counter(r.best() for r in free)
        darker = sum(1 for r in free if r.best() != r.best(free=True))
        lines.append(f"{len(free)} roads have no class; the best classes they meet: "
                     + ", ".join(f"{v} × {k}" for k, v in best.most_common())
                     + f". For {darker} of them the buildings' shadows lower the best class met.")
    lines.append("The least uniform roads (U0 = E_min / Ē with shadows; unoccluded in brackets): "
                 + "; ".join(f"{r.road.name} {r.figures()[2]:.2f} ({r.figures(free=True)[2]:.2f})"
                             for r in worst(results)) + ".")
    return lines


def worst(results: list[RoadResult], n: int = 5) -> list[RoadResult]:
    lit = [r for r in results if r.figures()[0] > 0]
    return sorted(lit, key=lambda r: r.figures()[2])[:n]


def write_report(results: list[RoadResult], folder: Path, title: str, lamp_xy: dict[str, np.ndarray],
                 mf: float) -> list[Path]:
    """``folder/report.md`` (with ``folder/roads/N.png``), ``folder/report.html`` and ``folder/roads.csv``."""
    (folder / "roads").mkdir(parents=True, exist_ok=True)
    rows = [_row(k, r) for k, r in enumerate(results)]
    with atomic_path(folder / "roads.csv") as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, CSV_COLUMNS)
            w.writeheader()
            w.writerows(rows)
    head = summary(results)
    md = [f"# EN 13201 street lighting report: {title}", "", *[f"{s}\n" for s in head],
          f"Maintenance factor {mf:g}. {METHOD}", ""]
    page = [f"<h1>EN 13201 street lighting report: {html.escape(title)}</h1>",
            *[f"<p>{html.escape(s).replace('**', '')}</p>" for s in head],
            f"<p class=method>Maintenance factor {mf:g}. {html.escape(METHOD).replace('*', '')}</p>",
            "<table><tr><th>road</th><th>class</th><th>Ē lx</th><th>E_min lx</th><th>U0</th><th>verdict</th></tr>",
            *[f"<tr><td><a href='#road{k}'>{html.escape(row['name'])}</a></td><td>{row['class']}</td>"
              f"<td>{row['E_avg']:.2f}</td><td>{row['E_min']:.2f}</td><td>{row['U0']:.2f}</td>"
              f"<td>{html.escape(row['verdict'])}</td></tr>" for k, row in enumerate(rows)], "</table>"]
    for k, (r, row) in enumerate(zip(results, rows)):
        png = _figure(r, lamp_xy)
        with atomic_path(folder / "roads" / f"{k}.png") as tmp:
            tmp.write_bytes(png)
        facts = (f"{row['kind']}, {row['width_m']:g} m wide" + (f", {row['lanes']} lanes" if row["lanes"] else "")
                 + f"; {row['points']} points in {row['fields']} fields (mean S {row['spacing_m']:g} m)"
                 + (f", {row['points_under_buildings']} under buildings left out"
                    if row["points_under_buildings"] else ""))
        table = [("Ē, lx", row["E_avg"], row["E_avg_unoccluded"]),
                 ("E_min, lx", row["E_min"], row["E_min_unoccluded"]), ("U0", row["U0"], row["U0_unoccluded"])]
        lamps = ", ".join(r.lamps) or "none"
        md += [f"## {k}. {r.road.name} — {row['class'] or 'no class'}", "", f"**{row['verdict']}** "
               f"(unoccluded: {row['verdict_unoccluded']}). {facts}.", "", f"![road {k}](roads/{k}.png)", "",
               "| | with shadows | unoccluded |", "|---|---|---|",
               *[f"| {a} | {b:.3f} | {c:.3f} |" for a, b, c in table], "", f"Lamps: {lamps}.", ""]
        page += [f"<section id='road{k}'><h2>{k}. {html.escape(r.road.name)} — {row['class'] or 'no class'}</h2>",
                 f"<p><b>{html.escape(row['verdict'])}</b> (unoccluded: {html.escape(row['verdict_unoccluded'])}). "
                 f"{html.escape(facts)}.</p>",
                 f"<img alt='road {k}' src='data:image/png;base64,{base64.b64encode(png).decode()}'>",
                 "<table><tr><th></th><th>with shadows</th><th>unoccluded</th></tr>",
                 *[f"<tr><td>{a}</td><td>{b:.3f}</td><td>{c:.3f}</td></tr>" for a, b, c in table], "</table>",
                 f"<p>Lamps: {html.escape(lamps)}.</p></section>"]
    write_text(folder / "report.md", "\n".join(md) + "\n")
    style = ("body{font:14px system-ui,sans-serif;max-width:60em;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px}"
             "section{page-break-before:always;margin-top:2em}.method{color:#555}img{max-width:100%}")
    write_text(folder / "report.html", f"<!doctype html><html lang=en><meta charset=utf-8><title>"
                                       f"{html.escape(title)} · EN 13201</title><style>{style}</style><body>"
               + "\n".join(page) + "</body></html>\n")
    return [folder / "report.md", folder / "report.html", folder / "roads.csv"]
