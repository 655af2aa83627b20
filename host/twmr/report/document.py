"""The comparison report: PNG figures and one document rendered both as Markdown and as plain HTML (no new deps).

``write_report(result, out_dir)`` writes ``report.md``, ``report.html``,
``compare.json`` and ``figures/*.png`` into ``out_dir``. The document is
built once as a list of blocks (headings, paragraphs, lists, tables,
figures) and rendered twice, so the Markdown and the HTML say the same
thing. Inline markup in text: ``code``, **bold** and [text](link).
"""

from __future__ import annotations

import html
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from twmr.errors import UsageError
from twmr.report.compare import (
    HEADLINE,
    OUTPUT_STATES,
    SWEEP_REFERENCE,
    THESIS_CITATION,
    THESIS_NUMBERS,
    THESIS_YAW0_TABLE_5_4,
    VARIANT_ORDER,
    VARIANTS,
    CompareResult,
    iae_sum,
    metric,
    ratio,
    relative_status,
)
from twmr.report.figures import comparison_figure
from twmr.report.figures import save as save_figure
from twmr.report.tables import COLUMNS, THESIS_TABLES
from twmr.sim.continuous import SimResult

#: Short labels of the variants (figures, tables).
LABELS = {
    "continuous": "OISMC continuous",
    "discrete": "OISMC discrete float",
    "twin": "OISMC fixed-point twin",
    "hil": "OISMC firmware (HIL)",
    "baseline": "nominal alone, continuous",
    "baseline-discrete": "nominal alone, discrete",
}
_COLOURS = {
    "continuous": "tab:blue",
    "discrete": "tab:orange",
    "twin": "tab:green",
    "hil": "tab:purple",
    "baseline": "tab:red",
    "baseline-discrete": "tab:brown",
}
_STATE_INDEX = {"tilt": 0, "position": 2, "yaw": 4}


# ------------------------------------------------------------------------------ the document ----
@dataclass
class Document:
    """Blocks rendered to Markdown and to HTML."""

    title: str
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        """A heading (level 2..4; level 1 is the title)."""
        self.blocks.append(("h", (level, text)))

    def p(self, text: str) -> None:
        """A paragraph."""
        self.blocks.append(("p", text))

    def ul(self, items: Sequence[str]) -> None:
        """A bulleted list."""
        self.blocks.append(("ul", list(items)))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[str]], caption: str | None = None) -> None:
        """A table (first column left-aligned, the rest right-aligned)."""
        self.blocks.append(("table", (list(header), [list(r) for r in rows], caption)))

    def img(self, path: str, caption: str) -> None:
        """A figure (path relative to the report)."""
        self.blocks.append(("img", (path, caption)))

    def code(self, text: str) -> None:
        """A preformatted block."""
        self.blocks.append(("code", text))

    # --- Markdown ---
    def to_markdown(self) -> str:
        """The document as GitHub-flavoured Markdown."""
        out = [f"# {self.title}", ""]
        for kind, val in self.blocks:
            if kind == "h":
                out += [f"{'#' * val[0]} {val[1]}", ""]
            elif kind == "p":
                out += [val, ""]
            elif kind == "ul":
                out += [f"- {item}" for item in val] + [""]
            elif kind == "table":
                header, rows, caption = val
                if caption:
                    out += [f"*{caption}*", ""]
                out.append("| " + " | ".join(_md_cell(c) for c in header) + " |")
                out.append("|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|")
                out += ["| " + " | ".join(_md_cell(c) for c in r) + " |" for r in rows]
                out.append("")
            elif kind == "img":
                path, caption = val
                out += [f"![{caption}]({path})", "", f"*{caption}*", ""]
            elif kind == "code":
                out += ["```", val, "```", ""]
        return "\n".join(out).rstrip() + "\n"

    # --- HTML ---
    def to_html(self) -> str:
        """The document as one self-contained HTML page (figures by relative path)."""
        body: list[str] = [f"<h1>{_inline(self.title)}</h1>"]
        toc: list[str] = []
        n = 0
        for kind, val in self.blocks:
            if kind == "h":
                level, text = val
                n += 1
                anchor = f"s{n}"
                body.append(f'<h{level} id="{anchor}">{_inline(text)}</h{level}>')
                if level == 2:
                    toc.append(f'<li><a href="#{anchor}">{_inline(text)}</a></li>')
            elif kind == "p":
                body.append(f"<p>{_inline(val)}</p>")
            elif kind == "ul":
                body.append("<ul>" + "".join(f"<li>{_inline(i)}</li>" for i in val) + "</ul>")
            elif kind == "table":
                header, rows, caption = val
                cap = f"<caption>{_inline(caption)}</caption>" if caption else ""
                head = "".join(f"<th>{_inline(c)}</th>" for c in header)
                trs = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in rows)
                body.append(f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{trs}</tbody></table>")
            elif kind == "img":
                path, caption = val
                body.append(
                    f'<figure><a href="{html.escape(path)}">'
                    f'<img src="{html.escape(path)}" alt="{html.escape(caption)}">'
                    f"</a><figcaption>{_inline(caption)}</figcaption></figure>"
                )
            elif kind == "code":
                body.append(f"<pre>{html.escape(val)}</pre>")
        nav = f"<nav><strong>Contents</strong><ol>{''.join(toc)}</ol></nav>" if toc else ""
        return (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(self.title)}</title><style>{_CSS}</style></head><body>"
            + body[0]
            + nav
            + "".join(body[1:])
            + "</body></html>\n"
        )


_CSS = """
body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;max-width:1180px;margin:2em auto;padding:0 1em;
color:#1b1b1b;line-height:1.45}
h1{border-bottom:2px solid #444;padding-bottom:.2em}h2{border-bottom:1px solid #bbb;margin-top:2em}
table{border-collapse:collapse;margin:.6em 0 1.2em;font-size:13px}caption{text-align:left;font-style:italic;
padding:.3em 0}th,td{border:1px solid #ccc;padding:3px 7px}th{background:#f0f0f0}td{text-align:right}
td:first-child,th:first-child{text-align:left}tr:nth-child(even) td{background:#fafafa}
code{background:#f3f3f3;padding:0 3px;border-radius:3px;font-size:90%}pre{background:#f6f6f6;padding:.7em;
overflow-x:auto}figure{margin:1em 0}figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:13px;
color:#444}nav{background:#f7f7f7;border:1px solid #ddd;padding:.5em 1em;margin:1em 0}nav ol{margin:.3em 0}
"""


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _inline(text: str) -> str:
    """Escape, then render `code`, **bold** and [text](url)."""
    parts = re.split(r"(`[^`]+`)", text)
    out = []
    for part in parts:
        if part.startswith("`") and part.endswith("`") and len(part) > 1:
            out.append(f"<code>{html.escape(part[1:-1])}</code>")
            continue
        s = html.escape(part, quote=False)
        s = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", s)
        s = re.sub(r"\[([^\]]+)\]\(([^)\s]+)\)", r'<a href="\2">\1</a>', s)
        out.append(s)
    return "".join(out)


# --------------------------------------------------------------------------------- formatting ----
def fmt(v: float | None, digits: int = 4) -> str:
    """A table number in the thesis' style (4 decimals); '–' when undefined."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}"


def fmt_ratio(r: float | None) -> str:
    """'×1.023' or '' when undefined."""
    return "" if r is None else f"×{r:.3f}"


def fmt_g(v: float | None, digits: int = 3) -> str:
    """Compact general format; '–' when undefined."""
    return "–" if v is None else f"{v:.{digits}g}"


def _status_text(entry: dict[str, Any]) -> str:
    st = entry.get("status", "?")
    reason = entry.get("reason")
    return st if not reason else f"{st}: {reason}"


# ----------------------------------------------------------------------------------- figures ----
def _save(fig: Figure, out_dir: Path, name: str) -> str:
    save_figure(fig, out_dir / "figures" / name)
    return f"figures/{name}"


def _named(r: SimResult, variant: str) -> SimResult:
    from dataclasses import replace

    return replace(r, controller=LABELS[variant])


def overlay_figure(traces: dict[str, SimResult], title: str) -> Figure:
    """twmr.report.figures' overlay (tilt, position, yaw, torques, sliding variables) of every variant present."""
    order = [v for v in VARIANT_ORDER if v in traces]
    return comparison_figure([_named(traces[v], v) for v in order], title)


def _chatter_window(r: SimResult, width_s: float = 0.3) -> tuple[float, float]:
    """The ``width_s`` window after the first second where the torque varies most (the chattering)."""
    t, u = r.t, r.u
    if len(t) < 3:
        return float(t[0]), float(t[-1])
    dt = float(np.median(np.diff(t)))
    n = max(2, round(width_s / dt))
    tv = np.abs(np.diff(u, axis=0)).sum(axis=1)
    start = int(np.searchsorted(t, min(1.0, t[-1] / 4)))
    if len(tv) - start <= n:
        return float(t[0]), float(min(t[-1], t[0] + width_s))
    c = np.convolve(tv[start:], np.ones(n), mode="valid")
    i = start + int(np.argmax(c))
    return float(t[i]), float(t[i] + width_s)


def effort_figure(
    traces: dict[str, SimResult], title: str, delta: float, torque_lsb: float, shadow: np.ndarray | None = None
) -> Figure:
    """Wheel torque over the run, a zoom on its chattering (held samples as steps), |s| against delta."""
    fig = Figure(figsize=(15, 9), layout="constrained")
    grid = fig.add_gridspec(2, 2)
    ax_full = fig.add_subplot(grid[0, 0])
    ax_zoom = fig.add_subplot(grid[0, 1])
    ax_s = fig.add_subplot(grid[1, 0])
    ax_d = fig.add_subplot(grid[1, 1])
    ref = traces.get("discrete") or traces.get("twin") or next(iter(traces.values()))
    t0, t1 = _chatter_window(ref)
    for v in VARIANT_ORDER:
        r = traces.get(v)
        if r is None:
            continue
        steps = v != "continuous" and v != "baseline"
        kw: dict[str, Any] = {"drawstyle": "steps-post"} if steps else {}
        ax_full.plot(r.t, r.u[:, 0], color=_COLOURS[v], label=LABELS[v], linewidth=1.0, **kw)
        sel = (r.t >= t0 - 0.02) & (r.t <= t1 + 0.02)
        ax_zoom.plot(
            r.t[sel],
            r.u[sel, 0],
            color=_COLOURS[v],
            label=LABELS[v],
            linewidth=1.3,
            marker="." if steps else None,
            markersize=3,
            **kw,
        )
        if r.s.any():
            top = v == "continuous"
            ax_s.semilogy(
                r.t,
                np.maximum(np.hypot(r.s[:, 0], r.s[:, 1]), 1e-9),
                color=_COLOURS[v],
                label=LABELS[v],
                linewidth=1.6 if top else 0.9,
                zorder=5 if top else 2,
            )
    ax_full.axvspan(t0, t1, color="0.85", zorder=0)
    ax_full.set_title("left wheel torque C_L over the run (grey: the zoom window)")
    ax_full.set_xlabel("t (s)")
    ax_full.set_ylabel("C_L (N*m)")
    ax_full.legend(fontsize="small")
    ax_zoom.set_title(f"zoom {t0:.2f}-{t1:.2f} s: the held samples and the relay's chattering")
    ax_zoom.set_xlabel("t (s)")
    ax_zoom.set_ylabel("C_L (N*m)")
    ax_zoom.legend(fontsize="small")
    ax_s.axhline(delta, color="k", linestyle="--", linewidth=1.0, label=f"boundary layer delta = {delta:g}")
    ax_s.set_title("sliding variable |s| (eq. 4.33 and its discrete image)")
    ax_s.set_xlabel("t (s)")
    ax_s.set_ylabel("|s| (N*m*s)")
    ax_s.set_ylim(bottom=1e-7)
    ax_s.legend(fontsize="small")
    tw, di = traces.get("twin"), traces.get("discrete")
    drawn = False
    if tw is not None and di is not None and len(tw.t) == len(di.t):
        d = (tw.u - di.u) / torque_lsb
        ax_d.plot(
            tw.t, d[:, 0], color="0.75", linewidth=0.6, label="C_L, separate closed loops (trajectories drift apart)"
        )
        drawn = True
    if tw is not None and shadow is not None and len(shadow) == len(tw.t):
        d = (tw.u - shadow) / torque_lsb
        ax_d.plot(tw.t, d[:, 0], color="tab:green", linewidth=0.9, label="C_L, same inputs (the arithmetic alone)")
        ax_d.plot(tw.t, d[:, 1], color="tab:olive", linewidth=0.9, linestyle=":", label="C_R, same inputs")
        drawn = True
    if drawn:
        ax_d.set_title("fixed-point twin minus float discrete torque")
        ax_d.set_ylabel(f"difference in torque LSB ({torque_lsb:g} N*m)")
        ax_d.legend(fontsize="small")
    else:
        ax_d.text(0.5, 0.5, "twin or float run missing", ha="center", va="center", transform=ax_d.transAxes)
    ax_d.set_xlabel("t (s)")
    for ax in (ax_full, ax_zoom, ax_s, ax_d):
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    return fig


def _state_status(p: dict[str, Any], state: str | None) -> str:
    """A sweep point's marker status for one output: its run status, or 'not-settled' if that output left the band."""
    st = str(p["status"])
    if state is None or st != "not-settled" or not p.get("metrics"):
        return st
    sm = p["metrics"]["states"][state]
    if sm.get("stepinfo") is not None and sm["stepinfo"].get("settling_time_s") is None:
        return "not-settled"
    return "ok"


def _mark(
    ax: Axes,
    xs: Sequence[float],
    ys: Sequence[float | None],
    statuses: Sequence[str],
    colour: str,
    label: str,
    ls: str = "-",
) -> None:
    """A sweep curve: filled markers = ok, open = not settled (2 % band lost), x at the axis top = unstable."""
    x_ok = [x for x, y, s in zip(xs, ys, statuses, strict=True) if y is not None]
    y_ok = [y for y in ys if y is not None]
    ax.plot(x_ok, y_ok, color=colour, linestyle=ls, linewidth=1.2, label=label)
    for x, y, s in zip(xs, ys, statuses, strict=True):
        if y is None:
            continue
        if s == "ok":
            ax.plot([x], [y], marker="o", color=colour, markersize=4)
        else:
            ax.plot([x], [y], marker="o", markerfacecolor="white", color=colour, markersize=6)
    for x, s in zip(xs, statuses, strict=True):
        if s == "unstable":
            ax.plot(
                [x], [1.0], marker="x", color=colour, markersize=9, transform=ax.get_xaxis_transform(), clip_on=False
            )


def ts_figure(doc: dict[str, Any], name: str) -> Figure:
    """Rise, settling, overshoot and IAE of tilt/position/yaw against Ts for one scenario."""
    sw = doc["sweeps"]["ts"][name]
    cont = doc["scenarios"].get(name, {}).get("variants", {})
    fields = (
        ("rise_time_s", "rise time (s)"),
        ("settling_time_s", "settling time (s)"),
        ("overshoot_pct", "overshoot (%)"),
        ("iae", "IAE"),
    )
    fig = Figure(figsize=(16, 10), layout="constrained")
    axes = fig.subplots(3, 4, squeeze=False)
    for i, st in enumerate(OUTPUT_STATES):
        for j, (fld, lab) in enumerate(fields):
            ax = axes[i][j]
            for v, ls in (("discrete", "-"), ("twin", "--"), ("baseline-discrete", ":")):
                pts = sw.get(v, {})
                keys = sorted(pts, key=float)
                xs = [float(k) for k in keys]
                ys = [metric(pts[k], st, fld) for k in keys]
                _mark(ax, xs, ys, [_state_status(pts[k], st) for k in keys], _COLOURS[v], LABELS[v], ls)
            for v in ("continuous", "baseline"):
                c = metric(cont.get(v), st, fld)
                if c is not None:
                    ax.axhline(
                        c,
                        color=_COLOURS[v],
                        linewidth=0.9,
                        linestyle="-." if v == "baseline" else "-",
                        alpha=0.7,
                        label=f"{LABELS[v]}",
                    )
            ax.axvspan(doc["supported_ts_ms"]["discrete"][0], doc["supported_ts_ms"]["twin"][0], color="0.92", zorder=0)
            ax.set_xscale("log")
            ax.set_title(f"{st}: {lab}", fontsize="medium")
            ax.set_xlabel("Ts (ms)")
            ax.grid(True, alpha=0.3, which="both")
            if i == 0 and j == 0:
                ax.legend(fontsize="x-small")
    fig.suptitle(
        f"{name}: metrics against the sample time (grey: below the twin's and the firmware's 1 ms floor; "
        "open marker: left the 2 % band; x: fell)"
    )
    return fig


def ts_summary_figure(doc: dict[str, Any]) -> Figure:
    """Summed IAE (tilt + position + yaw) relative to the continuous design, and torque chattering, against Ts."""
    fig = Figure(figsize=(15, 5.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    cmap = _scenario_colours(list(doc["sweeps"]["ts"]))
    for name, variants in doc["sweeps"]["ts"].items():
        base = iae_sum(doc["scenarios"].get(name, {}).get("variants", {}).get("continuous"))
        for v, ls in (("discrete", "-"), ("twin", "--")):
            pts = variants.get(v, {})
            keys = sorted(pts, key=float)
            xs = [float(k) for k in keys]
            ys = [ratio(iae_sum(pts[k]), base) for k in keys]
            _mark(ax1, xs, ys, [pts[k]["status"] for k in keys], cmap[name], name if v == "discrete" else "", ls)
            ch = [pts[k]["metrics"]["chattering"] if pts[k].get("metrics") else None for k in keys]
            _mark(ax2, xs, ch, [pts[k]["status"] for k in keys], cmap[name], name if v == "discrete" else "", ls)
        cont = doc["scenarios"].get(name, {}).get("variants", {}).get("continuous", {})
        if cont.get("metrics"):
            ax2.axhline(cont["metrics"]["chattering"], color=cmap[name], linewidth=0.8, linestyle=":")
    ax1.axhline(1.0, color="k", linewidth=0.8)
    ax1.set_xscale("log")
    ax1.set_title("summed IAE / continuous (solid: float discrete, dashed: twin)")
    ax1.set_xlabel("Ts (ms)")
    ax1.set_ylabel("IAE ratio")
    ax1.grid(True, alpha=0.3, which="both")
    ax1.legend(fontsize="x-small", ncol=2)
    ax2.set_xscale("log")
    ax2.set_yscale("log")
    ax2.set_title("chattering: total variation of C_L + C_R (N*m); dotted: continuous")
    ax2.set_xlabel("Ts (ms)")
    ax2.grid(True, alpha=0.3, which="both")
    return fig


def _scenario_colours(names: list[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cm = colormaps["tab20"]
    return {n: cm(i % 20) for i, n in enumerate(names)}


def word_figure(doc: dict[str, Any]) -> Figure:
    """Summed IAE of the twin relative to the float discrete controller against word length and s fraction bits."""
    fig = Figure(figsize=(15, 5.5), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    cmap = _scenario_colours(list(doc["sweeps"]["word"]))
    for ax, sweep, xlabel in (
        (ax1, "word", "word length W (bits)"),
        (ax2, "sfrac", "fraction bits of s (at the design's W)"),
    ):
        refused_x: set[float] = set()
        for name, variants in doc["sweeps"][sweep].items():
            base = iae_sum(doc["scenarios"].get(name, {}).get("variants", {}).get("discrete"))
            pts = variants.get("twin", {})
            keys = sorted(pts, key=float)
            xs = [float(k) for k in keys]
            ys = [ratio(iae_sum(pts[k]), base) for k in keys]
            _mark(ax, xs, ys, [pts[k]["status"] for k in keys], cmap[name], name)
            refused_x |= {float(k) for k in keys if pts[k]["status"] == "refused"}
        for x in sorted(refused_x):
            ax.axvspan(x - 0.5, x + 0.5, color="0.85", zorder=0)
        ax.axhline(1.0, color="k", linewidth=0.8)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("summed IAE: twin / float discrete")
        ax.grid(True, alpha=0.3, which="both")
    ax1.set_title("word length (formats proposed by twmr.fixedpoint.formats; grey: codegen refuses)")
    ax2.set_title("fraction bits of the sliding variable s (pinned; grey: refused)")
    ax1.legend(fontsize="x-small", ncol=2)
    return fig


def map_figure(doc: dict[str, Any]) -> Figure:
    """Rejection ratio over (amplitude, eta) for the continuous and discrete OISMC, with eq. 4.45's line."""
    rob = doc["robustness"]
    fig = Figure(figsize=(17, 7.0), layout="constrained")
    axes = fig.subplots(1, 3)
    norm = LogNorm(vmin=1e-3, vmax=1.0)
    im = None
    for ax, kind in zip(axes[:2], ("continuous", "discrete"), strict=True):
        m = rob[kind]
        etas = m["eta"]
        cols = [j for j, a in enumerate(m["amplitude_nm"]) if a > 0]
        amps = [m["amplitude_nm"][j] for j in cols]
        rr = [[m["rejection_ratio"][i][j] for j in cols] for i in range(len(etas))]
        sts = [[m["status"][i][j] for j in cols] for i in range(len(etas))]
        data = np.array([[np.nan if v is None else max(v, 1e-3) for v in row] for row in rr], dtype=float)
        im = ax.imshow(data, origin="lower", aspect="auto", cmap="viridis_r", norm=norm)
        for i in range(len(etas)):
            for j in range(len(amps)):
                st = sts[i][j]
                val = rr[i][j]
                txt = "fell" if st == "unstable" else ("" if val is None else f"{val:.2g}")
                colour = "white" if val is not None and val > 0.05 else "black"
                ax.text(j, i, txt, ha="center", va="center", fontsize=7, color=colour)
                if st == "not-settled":
                    ax.add_patch(_rect(j, i, "red"))
        _bound_lines(ax, etas, amps, rob["eq_4_45"]["rho"])
        if kind == "discrete":
            lim = rob["discrete_reaching_limit_eta"]
            yi = _index_of(etas, lim)
            if yi is not None:
                ax.axhline(
                    yi,
                    color="magenta",
                    linestyle="-.",
                    linewidth=1.2,
                    label=f"Ts (k + eta/delta) = 2 (eta = {lim:.3g})",
                )
        ax.set_xticks(range(len(amps)), [f"{a:g}" for a in amps])
        ax.set_yticks(range(len(etas)), [f"{e:g}" for e in etas])
        ax.set_xlabel("matched amplitude a (N*m), xi = [a sin t, -a cos t]")
        ax.set_ylabel("eta")
        ts = "" if m["ts_ms"] is None else f" at Ts = {m['ts_ms']:g} ms"
        ax.set_title(f"rejection ratio, {kind} OISMC{ts}", fontsize="medium")
        ax.legend(fontsize="x-small", loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2)
    if im is not None:
        fig.colorbar(
            im, ax=list(axes[:2]), label="rejection ratio (0 = xi has no effect, 1 = as bad as LQR alone)", shrink=0.85
        )
    # Chattering of the discrete controller (total variation of the torque over the run).
    m = rob["discrete"]
    ch = np.array([[np.nan if v is None else v for v in row] for row in m["chattering"]], dtype=float)
    ax = axes[2]
    im2 = ax.imshow(
        ch,
        origin="lower",
        aspect="auto",
        cmap="magma",
        norm=LogNorm(vmin=max(np.nanmin(ch), 1e-3), vmax=max(np.nanmax(ch), 1e-2)),
    )
    ax.set_xticks(range(len(m["amplitude_nm"])), [f"{a:g}" for a in m["amplitude_nm"]])
    ax.set_yticks(range(len(m["eta"])), [f"{e:g}" for e in m["eta"]])
    lim = rob["discrete_reaching_limit_eta"]
    yi = _index_of(m["eta"], lim)
    if yi is not None:
        ax.axhline(yi, color="cyan", linestyle="-.", linewidth=1.2, label=f"Ts (k + eta/delta) = 2 (eta = {lim:.3g})")
        ax.legend(fontsize="x-small", loc="upper center", bbox_to_anchor=(0.5, -0.13))
    ax.set_xlabel("amplitude a (N*m)")
    ax.set_ylabel("eta")
    ax.set_title("torque chattering TV(u) (N*m), discrete OISMC", fontsize="medium")
    fig.colorbar(im2, ax=ax, shrink=0.85)
    fig.suptitle(
        f"Robustness map on {rob['scenario']}: is eq. 4.45 (eta >= |GBD| |xi| + rho) the real boundary? "
        "(red box: the 2 % band is lost; 'fell': the robot fell)"
    )
    return fig


def _rect(j: int, i: int, colour: str) -> Any:
    from matplotlib.patches import Rectangle

    return Rectangle((j - 0.5, i - 0.5), 1.0, 1.0, fill=False, edgecolor=colour, linewidth=1.6)


def _index_of(values: Sequence[float], v: float) -> float | None:
    """Fractional index of ``v`` on a log-spaced sorted axis (None outside it)."""
    if v <= 0 or not values or v < values[0] or v > values[-1]:
        return None
    return float(np.interp(math.log(v), [math.log(x) for x in values], list(range(len(values)))))


def _bound_lines(ax: Axes, etas: Sequence[float], amps: Sequence[float], rho: float) -> None:
    xs = np.linspace(0, len(amps) - 1, 200)
    a_of_x = np.interp(xs, list(range(len(amps))), list(amps))
    for offset, style, label in (
        (rho, "-", f"eq. 4.45: eta = a + rho ({rho:g})"),
        (0.0, "--", "eta = |xi| = a (rho = 0)"),
    ):
        ys = [(_index_of(etas, a + offset) if a + offset > 0 else None) for a in a_of_x]
        px = [x for x, y in zip(xs, ys, strict=True) if y is not None]
        py = [y for y in ys if y is not None]
        if px:
            ax.plot(px, py, color="cyan" if offset else "orange", linestyle=style, linewidth=1.8, label=label)


# ------------------------------------------------------------------------------------ tables ----
def _variant_table(entry: dict[str, Any], state: str) -> tuple[list[str], list[list[str]]]:
    header = ["Variant", *(h for h, _ in COLUMNS)]
    cont = entry["variants"].get("continuous")
    rows = []
    for v in VARIANT_ORDER:
        e = entry["variants"].get(v)
        if e is None:
            continue
        if not e.get("metrics"):
            rows.append([LABELS[v], *([e.get("status", "–")] + [""] * (len(COLUMNS) - 1))])
            continue
        cells = [LABELS[v]]
        for _, fld in COLUMNS:
            val = metric(e, state, fld)
            r = ratio(val, metric(cont, state, fld)) if v != "continuous" else None
            cells.append(f"{fmt(val)} {fmt_ratio(r)}".strip())
        rows.append(cells)
    return header, rows


def _iae_ratio(e: dict[str, Any] | None, ref: dict[str, Any] | None) -> float | None:
    return ratio(iae_sum(e), iae_sum(ref))


def _effort_table(entry: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    header = [
        "Variant",
        "status",
        "control energy",
        "chattering TV(u)",
        "max abs C_L",
        "max abs C_R",
        "max abs s",
        "IAE sum",
    ]
    rows = []
    cont = entry["variants"].get("continuous")
    for v in VARIANT_ORDER:
        e = entry["variants"].get(v)
        if e is None:
            continue
        m = e.get("metrics")
        if not m:
            rows.append([LABELS[v], str(e.get("status", "?")), "", "", "", "", "", ""])
            continue
        rows.append(
            [
                LABELS[v],
                e["status"],
                fmt(m["control_energy"]),
                fmt(m["chattering"]),
                fmt(m["inputs"]["torque_left"]["peak_abs"]),
                fmt(m["inputs"]["torque_right"]["peak_abs"]),
                fmt(m["sliding_peak_abs"], 5),
                f"{fmt(iae_sum(e))} {fmt_ratio(_iae_ratio(e, cont) if v != 'continuous' else None)}".strip(),
            ]
        )
    return header, rows


def _thesis_rows(doc: dict[str, Any], state: str) -> list[list[str]]:
    th = doc["thesis"]
    ours = th["ours_on_thesis_eq_5_1"]
    rows = []
    for law, key in (("ISMC", "x0-oismc"), ("LQR", "x0-lqr")):
        printed = THESIS_NUMBERS[state][law]
        mine = ours[key]
        rows.append([f"thesis {law} (printed)", *(fmt(printed[f]) for _, f in COLUMNS)])
        cells = [f"ours {'OISMC' if law == 'ISMC' else 'LQR'}, thesis-eq-5.1"]
        for _, f in COLUMNS:
            v = metric(mine, state, f)
            cells.append(f"{fmt(v)} {fmt_ratio(ratio(v, printed[f]) if printed[f] else None)}".strip())
        rows.append(cells)
        if state == "yaw":
            a2 = ours[key.replace("x0", "yaw0")].get("a2_yaw_stepinfo")
            if a2:
                cells = [
                    f"ours {'OISMC' if law == 'ISMC' else 'LQR'}, yaw(0) = {THESIS_YAW0_TABLE_5_4:g}, App. A2 signal"
                ]
                for _, f in COLUMNS:
                    v = a2.get(f)
                    v = None if v is None else float(v)
                    cells.append(f"{fmt(v)} {fmt_ratio(ratio(v, printed[f]) if printed[f] else None)}".strip())
                rows.append(cells)
    return rows


# ----------------------------------------------------------------------------------- the text ----
def robustness_boundaries(doc: dict[str, Any]) -> list[dict[str, Any]]:
    """Per map and amplitude: eq. 4.45's eta, the smallest eta keeping the 2 % band (every larger eta too),
    the smallest eta rejecting 90 % of the disturbance's effect, and the ratio at eq. 4.45's eta."""
    rob = doc["robustness"]
    rho = rob["eq_4_45"]["rho"]
    rows = []
    for kind in ("continuous", "discrete"):
        m = rob[kind]
        for j, a in enumerate(m["amplitude_nm"]):
            if a == 0:
                continue
            col = [m["status"][i][j] for i in range(len(m["eta"]))]
            keep = None
            for i in range(len(m["eta"]) - 1, -1, -1):
                if col[i] != "ok":
                    break
                keep = m["eta"][i]
            r90 = next((eta for i, eta in enumerate(m["eta"]) if (m["rejection_ratio"][i][j] or 1.0) <= 0.1), None)
            at_bound = next((m["rejection_ratio"][i][j] for i, eta in enumerate(m["eta"]) if eta >= a + rho), None)
            rows.append(
                {"map": kind, "a": a, "eq_4_45": a + rho, "keep": keep, "r90": r90, "at_bound": at_bound, "column": col}
            )
    return rows


def _robustness_text(doc: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    rob = doc["robustness"]
    rho = rob["eq_4_45"]["rho"]
    rows = robustness_boundaries(doc)
    table = [
        [r["map"], f"{r['a']:g}", f"{r['eq_4_45']:g}", fmt_g(r["keep"]), fmt_g(r["r90"]), fmt_g(r["at_bound"], 2)]
        for r in rows
    ]
    bullets = [
        f"Eq. 4.45 asks eta >= |GBD| |xi| + rho = a + {rho:g} (G = pinv(B), so |GBD| = 1, and |xi(t)| = a for the "
        "thesis' shape). The boundary layer delta and the k s term make the relay a finite-gain feedback, so the "
        "rejection improves smoothly with eta / a instead of switching on at the bound."
    ]
    cont = [r for r in rows if r["map"] == "continuous"]
    known = [r for r in cont if r["keep"] is not None]
    unsafe = [r for r in cont if r["keep"] is None or r["keep"] > r["eq_4_45"] + 1e-12]
    if known:
        rel = ", ".join(f"{r['keep'] / r['a']:.2g} a at a = {r['a']:g}" for r in known)
        bullets.append(
            "Measured (continuous): the 2 % band is kept from eta = " + rel + " N*m (smallest eta on the grid from "
            "which every larger one keeps it). "
            + (
                "Eq. 4.45 is therefore sufficient at every amplitude on the map, but not necessary: it is most "
                "conservative for small disturbances, where the linear k s term alone keeps the band, and approaches "
                "the measured boundary eta ~ |xi| (eq. 4.45 without its margin rho) for large ones."
                if not unsafe
                else "At a = "
                + ", ".join(f"{r['a']:g}" for r in unsafe)
                + " N*m eta = a + rho did not keep the band: there eq. 4.45 is optimistic."
            )
        )
    r90 = [r for r in cont if r["r90"] is not None]
    if r90:
        bullets.append(
            "90 % of the disturbance's effect is removed from eta = "
            + ", ".join(f"{r['r90']:g} (a = {r['a']:g})" for r in r90)
            + "; at the eq. 4.45 value the remaining effect is "
            + ", ".join(f"{100 * r['at_bound']:.1f} %" for r in cont if r["at_bound"] is not None)
            + " of LQR's."
        )
    lim = rob["discrete_reaching_limit_eta"]
    dm = rob["discrete"]
    fell = sum(1 for row in dm["status"] for st in row if st == "unstable")
    ch = dm["chattering"]
    j_thesis = min(range(len(dm["amplitude_nm"])), key=lambda j: abs(dm["amplitude_nm"][j] - 0.05))
    col = [ch[i][j_thesis] for i in range(len(dm["eta"]))]
    ratio_txt = ""
    if col[0] and col[-1]:
        ratio_txt = (
            f" At a = {dm['amplitude_nm'][j_thesis]:g} N*m the torque's total variation grows from {col[0]:.3g} N*m "
            f"(eta = {dm['eta'][0]:g}) to {col[-1]:.3g} N*m (eta = {dm['eta'][-1]:g})."
        )
    bullets.append(
        "Sampling adds an upper boundary eq. 4.45 does not know: near s = 0 the relay is a gain eta/delta, and the "
        f"discrete reaching law s+ = (1 - Ts (k + eta/delta)) s is stable only for eta < delta (2/Ts - k) = {lim:.3g} "
        f"at Ts = {dm['ts_ms']:g} ms (the fixed-point generator refuses such designs). Beyond it the relay "
        "saturates at "
        "|phi| = 1, so the loop "
        + (
            "stayed upright everywhere on the map, but the torque chatters (right panel)."
            if not fell
            else f"fell at {fell} map points."
        )
        + ratio_txt
    )
    return bullets, table


def _differences(doc: dict[str, Any]) -> list[str]:
    """Why our numbers differ from Tables 5.2-5.4, stated with the numbers of this run."""
    from twmr.sim.plant import plant as make_plant

    th = doc["thesis"]["ours_on_thesis_eq_5_1"]
    m_o, m_l = th["x0-oismc"], th["x0-lqr"]
    printed_b = make_plant("thesis-eq-5.1").b[1, 0]
    physical_b = make_plant("table-5.1").b[1, 0]
    out = []

    def cmp(state: str, law: str, entry: dict[str, Any], fld: str) -> str:
        ours = metric(entry, state, fld)
        pr = THESIS_NUMBERS[state][law][fld]
        return f"{fmt(ours, 3)} against {pr:.3f} ({fmt_ratio(ratio(ours, pr))})"

    out.append(
        "**Plant.** The thesis' printed linear plant (eq. 5.1) does not follow from its own Table 5.1 parameters "
        "(see twmr.sim.plant). The tables above use the printed plant (preset `thesis-eq-5.1`), as the thesis does: "
        "tilt "
        f"settling {cmp('tilt', 'ISMC', m_o, 'settling_time_s')}, tilt peak {cmp('tilt', 'ISMC', m_o, 'peak')}, "
        f"tilt IAE {cmp('tilt', 'ISMC', m_o, 'iae')}, position settling "
        f"{cmp('position', 'ISMC', m_o, 'settling_time_s')}. "
        f"The nonlinear Table 5.1 robot (`table-5.1`, the product's default) has b21 = {physical_b:.3f} against the "
        f"printed {printed_b:.3f} ({abs(printed_b / physical_b):.0f} times less torque authority on the tilt) and "
        "responds more slowly: its absolute numbers are not comparable with the tables, the ratios between "
        "variants are."
    )
    a2o = th["yaw0-oismc"].get("a2_yaw_stepinfo") or {}
    y0 = THESIS_YAW0_TABLE_5_4
    out.append(
        "**Table 5.4 (yaw) is from a different start.** Its peak 0.3000 at t = 0 and undershoot 150 % cannot come from "
        "x5(0) = -0.2: Appendix A2 converts the yaw by y5 = x5 + 0.2 (yr5 = 0.2) and stepinfo assumes yinit = 0, so y5 "
        f"must start at -0.3, i.e. x5(0) = {y0:g} (the case 1 yaw). Our OISMC from x5(0) = {y0:g} with that "
        "conversion: "
        f"peak {fmt(a2o.get('peak'), 3)} at {fmt(a2o.get('peak_time_s'), 2)} s, undershoot "
        f"{fmt(a2o.get('undershoot_pct'), 1)} %, rise {fmt(a2o.get('rise_time_s'), 4)} s (thesis 0.9783 s), overshoot "
        f"{fmt(a2o.get('overshoot_pct'), 3)} % (thesis 0.394 %). The row is reproduced, and its 150 % "
        "'undershoot' is an "
        "artefact of the conversion, not of the controller; from the thesis' own x5(0) = -0.2 there is no undershoot."
    )
    out.append(
        "**The LQR rows.** Same K, same matched disturbance, same printed plant: our LQR alone settles the tilt in "
        f"{fmt(metric(m_l, 'tilt', 'settling_time_s'), 3)} s (OISMC "
        f"{fmt(metric(m_o, 'tilt', 'settling_time_s'), 3)} s; "
        f"the thesis prints 4.497 s against 1.078 s) and overshoots the position by "
        f"{fmt(metric(m_l, 'position', 'overshoot_pct'), 2)} % (thesis 47.47 %). xi = 0.05 N*m is small against "
        f"|b21| = {abs(printed_b):.1f} rad/s^2 per N*m, so LQR's own gain rejects most of it. We could not reproduce "
        "the thesis' LQR rows with the documented set-up; the thesis does not say what else differed."
    )
    out.append(
        "**stepinfo definitions.** For the x5(0) = -0.5 run our TransientTime is "
        f"{fmt(a2o.get('transient_time_s'), 4)} s and SettlingTime {fmt(a2o.get('settling_time_s'), 4)} s "
        "(twmr.sim.metrics implements the R2021b+ definitions: the settling band is 2 % of the step, the transient "
        "band 2 % "
        "of the largest error); Table 5.4 prints a settling time of 1.8172 s, close to our transient time, so the "
        "thesis' MATLAB release probably defined the settling band differently."
    )
    out.append(
        f"**Grid.** Continuous runs are evaluated every {doc['config']['continuous_dt_out_s'] * 1e3:g} ms (the thesis' "
        "peak times are multiples of 10 ms, so its grid was probably 10 ms); sampled variants at their sample instants."
    )
    return out


def _intro_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: the run's facts and the headline."""
    cfg = doc["config"]
    an = doc["analysis"]
    cmd = " ".join(doc["command"]) if doc.get("command") else "twmr compare"
    cmd = " ".join(doc["command"]) if doc.get("command") else "twmr compare"
    d.p(
        f"Plant preset `{cfg['plant']}`, design `{cfg['design_source']}` (sha256 {cfg['design_sha256'][:12]}...), "
        f"Ts = {cfg['ts_ms']:g} ms, {cfg['word_bits']}-bit fixed point, torque limit "
        f"{doc['design']['torque_limit_nm']:g} N*m, "
        f"eta {doc['design']['eta']:g}, k {doc['design']['k']:g}, delta {doc['design']['delta']:g}. "
        f"Generated by `{cmd}` (twmr {doc['twmr_version']}); {doc['runs']['total']} runs "
        f"({doc['runs']['computed']} computed, {doc['runs']['cached']} from the cache) on {doc['runs']['workers']} "
        f"worker(s) in {doc['runs']['wall_s']:.0f} s. All numbers are in `compare.json`."
        + (" **Quick mode**: small sweeps." if cfg["quick"] else "")
    )
    if not (doc.get("hil") or {}).get("available"):
        d.p(f"**Skipped variant: the firmware over CAN** ({doc['hil']['reason']}).")
    else:
        for name, entry in doc["scenarios"].items():
            h = entry["variants"].get("hil") or {}
            if h.get("status") in ("failed", "skipped"):
                d.p(f"**The firmware over CAN {h['status']} on {name}** ({h.get('reason')}).")
    d.h(2, "Headline")
    d.ul([an["sentences"].get("ts", ""), an["sentences"].get("q", ""), an["sentences"].get("firmware", "")])
    if "overlay:" + HEADLINE in figures:
        d.img(
            figures["overlay:" + HEADLINE],
            f"{HEADLINE}: every variant overlaid (tilt, position, yaw, torques, sliding variables)",
        )


def _variants_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: the variants and what each one runs."""
    d.h(2, "Variants")
    rows = [[f"`{v}`", LABELS[v], VARIANTS[v]] for v in VARIANT_ORDER]
    d.table(["key", "label", "what runs"], rows)
    sup = doc["supported_ts_ms"]
    d.p(
        f"Supported sample times: float discrete {sup['discrete'][0]:g}-{sup['discrete'][1]:g} ms (below the 1 "
        "ms floor "
        "of `twmr.control.discrete` through a small adapter in `twmr.report.variants`, same ZOH / sampled-cost LQR), "
        "fixed-point twin and "
        f"firmware {sup['twin'][0]:g}-{sup['twin'][1]:g} ms (the codegen range of issue 3). Word lengths: the "
        "twin any W in "
        f"{doc['supported_word_bits']['twin'][0]}-{doc['supported_word_bits']['twin'][1]} bits with formats "
        "proposed by "
        "`twmr.fixedpoint.formats`, the generated C 16 and 32. All variants share the design's torque limit. The float "
        "discrete "
        "controller already sees the quantised sensor integers of the wire contract, so 'Ts cost' includes sensor "
        "quantisation and 'Q-format cost' is the controller arithmetic alone (twin against float on the same inputs)."
    )
    d.p(f"Metric conventions: {doc['metric_conventions']}.")


def _thesis_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: the thesis tables beside ours, and every variant on the headline scenario."""
    cfg = doc["config"]
    d.h(2, "Against the thesis (Tables 5.2-5.4, section 5.6.1)")
    d.p(f"Source: {THESIS_CITATION}")
    for state, heading, table in THESIS_TABLES:
        d.table(
            ["Methods", *(h for h, _ in COLUMNS)],
            _thesis_rows(doc, state),
            caption=f"{heading}: thesis {table} beside ours on the printed plant (×: ours / thesis)",
        )
    d.p("Why the numbers differ (docs/thesis-check.md goes through every table cell):")
    d.ul(_differences(doc))
    head = doc["scenarios"].get(HEADLINE)
    if head is not None:
        for state, heading, table in THESIS_TABLES:
            h, r = _variant_table(head, state)
            d.table(
                h,
                r,
                caption=f"{heading} in the layout of {table}: every variant on {cfg['plant']} "
                "(×: ratio to continuous OISMC)",
            )


def _ts_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: the sample time sweep."""
    cfg = doc["config"]
    an = doc["analysis"]
    d.h(2, "Sample time sweep")
    d.p(
        f"Ts from {cfg['ts_grid_ms'][0]:g} to {cfg['ts_grid_ms'][-1]:g} ms for the float discrete OISMC, the "
        "twin (from "
        "1 ms) and the discrete nominal law; the design is re-discretised at each Ts (sampled-cost dlqr or "
        "mapped poles, "
        "the discrete surface of docs/fixed-point.md)."
    )
    if "ts-summary" in figures:
        d.img(
            figures["ts-summary"],
            "summed IAE relative to the continuous design and torque chattering against Ts, every scenario",
        )
    for key in sorted(k for k in figures if k.startswith("ts:")):
        d.img(figures[key], f"{key[3:]}: rise, settling, overshoot and IAE against Ts")
    d.ul(_boundary_lines(an["ts_boundaries"], "Ts", "ms"))
    d.table(
        *_sweep_table(doc, "ts", "Ts (ms)"),
        caption="summed IAE / continuous OISMC, per scenario and Ts (status when not ok)",
    )


def _word_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: word length and fraction bits of s."""
    an = doc["analysis"]
    d.h(2, "Word length and fraction bits")
    d.p(
        "The twin at the design's Ts with every word W bits wide (products in 2W bits, formats proposed from "
        "the declared "
        "ranges with the design's margin), and at the design's W with the fraction bits of the sliding "
        "variable s pinned. "
        "A design `twmr.fixedpoint.formats` refuses (a gain that quantises too coarsely, delta below one LSB of s) is "
        "marked "
        "'refused': codegen would refuse it too."
    )
    if "word" in figures:
        d.img(
            figures["word"],
            "summed IAE of the twin relative to the float discrete controller against word length and s fraction bits",
        )
    d.ul(_boundary_lines(an["word_boundaries"], "W", "bits") + _boundary_lines(an["sfrac_boundaries"], "f_s", "bits"))
    d.table(
        *_sweep_table(doc, "word", "W (bits)", base="discrete"),
        caption="summed IAE / float discrete at the same Ts, per word length",
    )
    d.table(
        *_sweep_table(doc, "sfrac", "f_s (bits)", base="discrete"),
        caption="summed IAE / float discrete, per fraction bits of s",
    )
    why = _word_formats_text(doc)
    if why:
        d.p(why)
    refused = _refusal_reasons(doc)
    if refused:
        d.p("Refusals:")
        d.ul(refused)


def _robustness_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: the robustness map against eq. 4.45."""
    d.h(2, "Robustness map: is eq. 4.45 the real boundary?")
    rob = doc["robustness"]
    d.p(
        f"Scenario `{rob['scenario']}` with its matched disturbance scaled to amplitude a on both wheels, for "
        "each eta. "
        "Rejection ratio = max_t |x(t; xi) - x(t; 0)| over tilt, position and yaw with OISMC, divided by the same "
        "deviation with the nominal law alone: each run is compared with its own undisturbed run, so only the "
        f"disturbance's effect remains. {rob['eq_4_45']['bound']}."
    )
    if "map" in figures:
        d.img(
            figures["map"],
            "rejection ratio over amplitude and eta (continuous, discrete) and the discrete torque chattering",
        )
    bullets, rows = _robustness_text(doc)
    d.ul(bullets)
    d.table(
        [
            "map",
            "a (N*m)",
            "eq. 4.45 eta",
            "smallest eta keeping the 2 % band",
            "smallest eta with 90 % rejection",
            "ratio at eq. 4.45",
        ],
        rows,
        caption="the measured boundaries against eq. 4.45 ('–': none on the grid)",
    )


def _hil_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: the firmware over CAN, and the C core replayed on the twin."""
    an = doc["analysis"]
    d.h(2, "Firmware over CAN (HIL)")
    h = doc["hil"]
    if h["available"]:
        d.p(
            f"The firmware ran over {doc['config'].get('hil_channel', 'vcan0')} in lockstep (the host simulator owns "
            "time) for every scenario; its rows are the variant `hil` in the tables."
        )
    else:
        d.p(
            f"Skipped: {h['reason']}. The host kernel of this project's machines has no CAN; the guest kernel has "
            "vcan, so run the comparison there: `bash hil/vm/run-in-guest.sh --rwdir out -- .venv/bin/twmr compare "
            "--quick --out out/compare-hil`. Without the rig, the C core itself is still compared with the twin below."
        )
    hil_rows = []
    for name, e in doc["scenarios"].items():
        hv = e["variants"].get("hil", {})
        if hv.get("status") in (None, "skipped"):
            continue
        hc = e.get("comparisons", {}).get("hil-vs-twin", {})
        ex = hv.get("extra", {})
        hil_rows.append(
            [
                name,
                _status_text(hv),
                str(ex.get("mismatches", "–")),
                str(ex.get("steps", "–")),
                fmt_g(hc.get("max_abs_torque_diff_nm")),
                fmt_g(max(hc["max_abs_state_diff"]) if hc.get("max_abs_state_diff") else None),
                fmt_g(ex.get("wall_s")),
                _recording_link(hv.get("recording")),
            ]
        )
    if hil_rows:
        d.table(
            [
                "scenario",
                "status",
                "torque frames differing from the twin's",
                "steps",
                "max abs Δu vs twin (N*m)",
                "max abs Δx vs twin",
                "wall s",
                "recording",
            ],
            hil_rows,
            caption="the C firmware over SocketCAN in lockstep (twmr.hil.loop) against the twin's closed loop of the "
            "same scenario (in the figures the firmware's line covers the twin's); each run's MCAP recording opens "
            "in Foxglove or PlotJuggler (README, 'Watching a run')",
        )
    notable = [r for r in doc.get("recordings") or [] if r["notable"]]
    if notable:
        d.p("**Notable runs** (failed, fell, not settled, or a torque frame that differs from the twin's): "
            + "; ".join(f"{r['scenario']}: {r['notable']}, {_recording_link(r['recording'])} (`{r['replay']}` "
                        "in this folder)" for r in notable) + ".")  # fmt: skip
    elif doc.get("recordings"):
        d.p("No notable run: every recorded firmware-over-CAN run settled with every torque frame equal to the twin's.")
    fw = an["firmware_vs_twin"]
    if fw["c_core_replay"]:
        d.table(
            ["scenario", "C-core mismatching steps", "steps"],
            [[r["scenario"], str(r["mismatches"]), str(r["steps"])] for r in fw["c_core_replay"]],
            caption="the compiled C core (firmware/core/oismc.c + generated constants, twmr.target.verify's harness) "
            "replayed on each twin run's inputs and states",
        )


def _recording_link(path: str | None) -> str:
    """A report link to a recording (the document names it relative to the report folder), '–' without one."""
    if not path:
        return "–"
    return f"[{Path(path).name}]({path})"


def _scenarios_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: every scenario in detail."""
    d.h(2, "Every scenario in detail")
    rows = []
    for name, e in doc["scenarios"].items():
        v = e["variants"]
        cont = iae_sum(v.get("continuous"))
        rows.append(
            [
                name,
                *(
                    v[k]["status"]
                    + (
                        ""
                        if not v[k].get("metrics") or k == "continuous"
                        else " " + fmt_ratio(ratio(iae_sum(v[k]), cont))
                    )
                    for k in VARIANT_ORDER
                ),
            ]
        )
    d.table(
        ["scenario", *(LABELS[k] for k in VARIANT_ORDER)],
        rows,
        caption="status and summed IAE (tilt + position + yaw) relative to the continuous OISMC",
    )
    for name, e in doc["scenarios"].items():
        d.h(3, f"{name}")
        d.p(f"{e['scenario']['summary']} [{e['scenario']['source']}]; nominal law `{e['nominal']}`.")
        bad = [
            f"{LABELS[k]}: "
            + ("skipped (see 'Firmware over CAN')" if v.get("status") == "skipped" else _status_text(v))
            for k, v in e["variants"].items()
            if v.get("status") not in ("ok",)
        ]
        if bad:
            d.ul(bad)
        comp = e.get("comparisons", {})
        c = e["variants"]["twin"].get("extra", {}).get("c_core")
        facts = []
        if "twin-vs-discrete" in comp:
            tc = comp["twin-vs-discrete"]
            facts.append(
                f"twin against float (closed loops apart): max |Δu| = {tc['max_abs_torque_diff_nm']:.3g} N*m, "
                f"rms {tc['rms_torque_diff_nm']:.3g} N*m over {tc['steps']} steps"
            )
        if c:
            facts.append(
                f"C core replayed on the twin's inputs: {c['mismatches']} mismatching steps of {c['steps']}"
                if "mismatches" in c
                else f"C core replay skipped: {c.get('skipped')}"
            )
        if "hil-vs-twin" in comp:
            hc = comp["hil-vs-twin"]
            facts.append(
                f"HIL against twin: max |Δu| = {hc['max_abs_torque_diff_nm']:.3g} N*m over {hc['steps']} steps"
            )
        if facts:
            d.ul(facts)
        for state, heading, table in THESIS_TABLES:
            h, r = _variant_table(e, state)
            d.table(h, r, caption=f"{heading} ({table} layout, ×: ratio to continuous OISMC)")
        h, r = _effort_table(e)
        d.table(
            h,
            r,
            caption="effort: energy = integral (C_L^2 + C_R^2) dt; "
            "chattering = total variation of u on the variant's grid",
        )
        if f"overlay:{name}" in figures and name != HEADLINE:
            d.img(figures[f"overlay:{name}"], f"{name}: responses overlaid")
        if f"effort:{name}" in figures:
            d.img(
                figures[f"effort:{name}"],
                f"{name}: torque, its chattering (zoom), |s| against the boundary layer, twin minus float",
            )


def _reproduce_section(d: Document, doc: dict[str, Any], figures: dict[str, str]) -> None:
    """The report's section: the command that reproduces the report."""
    cmd = " ".join(doc["command"]) if doc.get("command") else "twmr compare"
    d.h(2, "Reproduce")
    d.code(
        "\n".join(
            [
                cmd,
                "# the cache (build/compare-cache) makes a rerun instant; --no-cache recomputes everything",
                "# HIL: run inside the guest kernel, which has vcan (after the same sweep on the host, whose cache",
                "# the guest then reads):",
                "bash hil/vm/run-in-guest.sh --rwdir out -- .venv/bin/twmr compare --quick --out out/compare-hil",
            ]
        )
    )


#: The report's sections in order (each writes its part of the document).
SECTIONS = (_intro_section, _variants_section, _thesis_section, _ts_section, _word_section, _robustness_section,
            _hil_section, _scenarios_section, _reproduce_section)  # fmt: skip


def build_document(res: CompareResult, figures: dict[str, str]) -> Document:
    """The report's document from the comparison result and the written figure paths, section by section."""
    doc = res.doc
    d = Document(
        f"Discrete vs continuous OISMC: what implementing the thesis controller costs ({doc['config']['plant']})"
    )
    for section in SECTIONS:
        section(d, doc, figures)
    return d


_REL_TEXT = {
    "lost-band": "lost the 2 % band",
    "as-reference": "not settled, like its reference",
    "unstable": "fell",
    "refused": "refused",
}


def _boundary_lines(bounds: dict[str, Any], what: str, unit: str) -> list[str]:
    """One bullet per variant whose every point is fine, one per scenario/variant with exceptions."""
    clean: dict[str, list[str]] = {}
    out = []
    for name, variants in bounds.items():
        for v, bad in variants.items():
            real = {k: st for k, st in bad.items() if st != "as-reference"}
            if not real:
                clean.setdefault(v, []).append(name)
                continue
            by: dict[str, list[str]] = {}
            for k, st in sorted(real.items(), key=lambda kv: float(kv[0])):
                by.setdefault(st, []).append(k)
            out.append(
                f"{name}, {LABELS.get(v, v)}: "
                + "; ".join(f"{_REL_TEXT.get(st, st)} at {what} = {', '.join(ks)} {unit}" for st, ks in by.items())
            )
    head = [
        f"{LABELS.get(v, v)}: stable and as settled as its reference at every {what} on the grid in "
        f"{len(names)} scenario(s) ({', '.join(names)})"
        for v, names in clean.items()
    ]
    return head + out


def _sweep_table(
    doc: dict[str, Any], sweep: str, label: str, base: str = "continuous"
) -> tuple[list[str], list[list[str]]]:
    data = doc["sweeps"][sweep]
    keys = sorted({k for variants in data.values() for pts in variants.values() for k in pts}, key=float)
    header = ["scenario / variant", *(f"{label} {k}" for k in keys)]
    rows = []
    for name, variants in data.items():
        main = doc["scenarios"].get(name, {}).get("variants", {})
        for v, pts in variants.items():
            ref = main.get(SWEEP_REFERENCE.get((sweep, v), base))
            b = iae_sum(ref)
            cells = [f"{name} / {v}"]
            for k in keys:
                p = pts.get(k)
                if p is None:
                    cells.append("n/a")
                elif p["status"] in ("ok", "not-settled") and p.get("metrics"):
                    r = ratio(iae_sum(p), b)
                    rel = relative_status(p, ref)
                    tag = {"ok": "", "lost-band": "**lost band** ", "as-reference": "(not settled) "}.get(
                        rel, rel + " "
                    )
                    cells.append(tag + fmt_g(r, 4))
                else:
                    cells.append(p["status"])
            rows.append(cells)
    return header, rows


def _word_formats_text(doc: dict[str, Any]) -> str | None:
    """Why short words cost so much: the LSBs the format proposal gives the nominal torque and s."""
    pts = doc["sweeps"]["word"].get(HEADLINE, {}).get("twin", {})
    rows = []
    design_w = int(doc["design"]["word_bits"])
    for w in sorted(pts, key=float):
        f = pts[w].get("extra", {}).get("formats")
        if f and (int(w) <= 20 or int(w) == design_w):
            rows.append((w, f))
    if not rows:
        return None
    torque_lsb = 2.0**-8
    parts = [
        f"W = {w}: u_e LSB 2^-{f['u_e']} = {2.0 ** -f['u_e']:.3g} N*m ({2.0 ** -f['u_e'] / torque_lsb:.3g} "
        "torque LSB), "
        f"s LSB {2.0 ** -f['s']:.3g} N*m*s"
        for w, f in rows
    ]
    return (
        "Why short words cost so much: the format of every signal is sized for its declared worst case (the "
        "nominal torque u_e for the full sensor ranges, e.g. a 4 rad tilt), so a short word leaves few fraction "
        "bits for the small values of normal operation: "
        + "; ".join(parts)
        + f" (design delta = {doc['design']['delta']:g} N*m*s). A nominal torque quantised coarser than the wire's "
        "2^-8 N*m shows as a small limit cycle that can keep position or yaw outside the 2 % band. Narrower "
        "declared ranges ([ranges] in the design file) give u_e more fraction bits at the same W (the proposal rule "
        "of docs/fixed-point.md section 2); docs/compare.md shows a 16-bit design that keeps the band that way."
    )


def _refusal_reasons(doc: dict[str, Any]) -> list[str]:
    seen: dict[str, str] = {}
    for sweep in ("word", "sfrac", "ts"):
        for variants in doc["sweeps"][sweep].values():
            for pts in variants.values():
                for k, p in pts.items():
                    if p["status"] == "refused":
                        seen.setdefault(f"{sweep} {k}", p["reason"])
    return [f"{k}: {v}" for k, v in sorted(seen.items())]


# ----------------------------------------------------------------------------------- writing ----
def check_out_dir(out_dir: Path) -> None:
    """A UsageError unless ``out_dir`` is a folder or can become one."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {str(out_dir)!r} is a file, not a folder")
    for parent in out_dir.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"--out {str(out_dir)!r}: {str(parent)!r} is a file, not a folder")
            break


def write_figures(res: CompareResult, out_dir: Path) -> dict[str, str]:
    """Every PNG of the report; returns {figure key: relative path}."""
    doc = res.doc
    figs: dict[str, str] = {}
    delta = float(doc["design"]["delta"])
    from twmr.sim.sensors import TORQUE_LSB_NM

    for name, traces in res.traces.items():
        if not traces:
            continue
        figs[f"overlay:{name}"] = _save(
            overlay_figure(traces, f"{name} on {doc['config']['plant']}: every variant"), out_dir, f"overlay-{name}.png"
        )
        figs[f"effort:{name}"] = _save(
            effort_figure(
                traces, f"{name}: control effort and sliding variable", delta, TORQUE_LSB_NM, res.shadow.get(name)
            ),
            out_dir,
            f"effort-{name}.png",
        )
    if doc["sweeps"]["ts"]:
        figs["ts-summary"] = _save(ts_summary_figure(doc), out_dir, "ts-summary.png")
        for name in doc["sweeps"]["ts"]:
            if name == HEADLINE or len(doc["sweeps"]["ts"]) <= 3:
                figs[f"ts:{name}"] = _save(ts_figure(doc, name), out_dir, f"ts-{name}.png")
    if doc["sweeps"]["word"]:
        figs["word"] = _save(word_figure(doc), out_dir, "word.png")
    figs["map"] = _save(map_figure(doc), out_dir, "map.png")
    return figs


def write_report(res: CompareResult, out_dir: Path) -> dict[str, str]:
    """Write report.md, report.html, compare.json and figures/ into ``out_dir``; returns the file paths."""
    check_out_dir(out_dir)
    try:
        (out_dir / "figures").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create --out {str(out_dir)!r}: {exc.strerror or exc}") from None
    figs = write_figures(res, out_dir)
    document = build_document(res, figs)
    files = {
        "markdown": str(out_dir / "report.md"),
        "html": str(out_dir / "report.html"),
        "json": str(out_dir / "compare.json"),
        "figures": str(out_dir / "figures"),
    }
    res.doc["files"] = {**files, "figure_list": sorted(figs.values())}
    try:
        (out_dir / "report.md").write_text(document.to_markdown())
        (out_dir / "report.html").write_text(document.to_html())
        (out_dir / "compare.json").write_text(
            json.dumps(finite(res.doc), indent=1, allow_nan=False, default=_json_default)
        )
    except OSError as exc:
        raise UsageError(f"cannot write the report into {str(out_dir)!r}: {exc.strerror or exc}") from None
    return files


def finite(v: Any) -> Any:
    """``v`` with every non-finite float replaced by None (strict JSON has no NaN or Infinity)."""
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: finite(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [finite(x) for x in v]
    return v


def _json_default(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON-able: {type(v).__name__}")
