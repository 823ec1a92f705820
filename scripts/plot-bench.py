#!/usr/bin/env python3
"""Turns the JSON of `fibvla bench history|serve|memory` into SVG charts.

Standard library only. Usage:

    scripts/plot-bench.py [docs/bench/*.json ...] [--out docs/bench]

Each input is recognised by its content: `history` results carry a
`config`, `serve` results a `transport`, `memory` results `rss_kib`.
Without arguments every docs/bench/*.json is plotted. Writes
<input-stem>-<chart>.svg next to the inputs (or under --out).
"""

import json
import math
import os
import sys
from xml.sax.saxutils import escape

PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2"]
FONT = "font-family='DejaVu Sans, Helvetica, Arial, sans-serif'"


def nice_max(v):
    """A round axis maximum at or above v."""
    if v <= 0:
        return 1.0
    exp = 10 ** math.floor(math.log10(v))
    for m in (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10):
        if m * exp >= v:
            return m * exp
    return 10 * exp


def fmt(v):
    if v == 0:
        return "0"
    if abs(v) >= 100:
        return f"{v:.0f}"
    if abs(v) >= 10:
        return f"{v:.1f}".rstrip("0").rstrip(".")
    return f"{v:.2f}".rstrip("0").rstrip(".")


class Svg:
    def __init__(self, width, height):
        self.w, self.h = width, height
        self.parts = []

    def add(self, s):
        self.parts.append(s)

    def text(self, x, y, s, size=12, anchor="middle", weight="normal", rotate=None, color="#222"):
        tr = f" transform='rotate({rotate} {x} {y})'" if rotate is not None else ""
        self.add(
            f"<text x='{x:.1f}' y='{y:.1f}' font-size='{size}' text-anchor='{anchor}' "
            f"font-weight='{weight}' fill='{color}' {FONT}{tr}>{escape(str(s))}</text>"
        )

    def rect(self, x, y, w, h, color, title=None):
        t = f"<title>{escape(title)}</title>" if title else ""
        self.add(f"<rect x='{x:.1f}' y='{y:.1f}' width='{max(w, 0):.1f}' height='{max(h, 0):.1f}' fill='{color}'>{t}</rect>")

    def line(self, x1, y1, x2, y2, color="#444", width=1, dash=None):
        d = f" stroke-dasharray='{dash}'" if dash else ""
        self.add(f"<line x1='{x1:.1f}' y1='{y1:.1f}' x2='{x2:.1f}' y2='{y2:.1f}' stroke='{color}' stroke-width='{width}'{d}/>")

    def polyline(self, pts, color, width=2, dash=None):
        d = f" stroke-dasharray='{dash}'" if dash else ""
        p = " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)
        self.add(f"<polyline points='{p}' fill='none' stroke='{color}' stroke-width='{width}'{d}/>")

    def circle(self, x, y, r, color):
        self.add(f"<circle cx='{x:.1f}' cy='{y:.1f}' r='{r}' fill='{color}'/>")

    def save(self, path):
        body = "\n".join(self.parts)
        with open(path, "w", encoding="utf-8") as f:
            f.write(
                f"<svg xmlns='http://www.w3.org/2000/svg' width='{self.w}' height='{self.h}' "
                f"viewBox='0 0 {self.w} {self.h}'>\n<rect width='100%' height='100%' fill='white'/>\n{body}\n</svg>\n"
            )
        print(f"wrote {path}")


def axes(svg, x0, y0, w, h, ymax, ylabel, ticks=5):
    """Y axis with grid; returns y(value) -> pixel."""
    def y(v):
        return y0 + h - (v / ymax) * h
    for i in range(ticks + 1):
        v = ymax * i / ticks
        svg.line(x0, y(v), x0 + w, y(v), "#e4e4e4")
        svg.text(x0 - 6, y(v) + 4, fmt(v), size=11, anchor="end")
    svg.line(x0, y0, x0, y0 + h, "#444")
    svg.line(x0, y0 + h, x0 + w, y0 + h, "#444")
    svg.text(x0 - 48, y0 + h / 2, ylabel, size=12, rotate=-90)
    return y


def legend(svg, x, y, items):
    """items: (label, color, dash or None, kind 'box'|'line')."""
    for i, (label, color, dash, kind) in enumerate(items):
        yy = y + i * 18
        if kind == "box":
            svg.rect(x, yy - 10, 12, 12, color)
        else:
            svg.line(x - 2, yy - 4, x + 14, yy - 4, color, 2, dash)
        svg.text(x + 18, yy, label, size=11, anchor="start")


def bar_panel(svg, x0, y0, w, h, groups, series, values, whiskers, ymax, ylabel, xlabel, title, ref=None):
    """Grouped bars: values[s][g]; whiskers[s][g] (or None) drawn as a tick."""
    svg.text(x0 + w / 2, y0 - 10, title, size=13, weight="bold")
    y = axes(svg, x0, y0, w, h, ymax, ylabel)
    gw = w / max(len(groups), 1)
    bw = gw * 0.8 / max(len(series), 1)
    for g, name in enumerate(groups):
        gx = x0 + g * gw + gw * 0.1
        for s, sname in enumerate(series):
            v = values[s][g]
            if v is None:
                continue
            color = PALETTE[s % len(PALETTE)]
            bx = gx + s * bw
            vv = min(v, ymax)
            svg.rect(bx, y(vv), bw - 2, y(0) - y(vv), color, f"{sname}, {name}: {fmt(v)}")
            if v > ymax:
                svg.text(bx + bw / 2, y0 + 10, f"{fmt(v)}", size=9)
            wv = whiskers[s][g] if whiskers else None
            if wv is not None:
                wy = y(min(wv, ymax))
                cx = bx + (bw - 2) / 2
                svg.line(cx, y(vv), cx, wy, "#111", 1)
                svg.line(cx - bw / 4, wy, cx + bw / 4, wy, "#111", 1.5)
        svg.text(x0 + g * gw + gw / 2, y0 + h + 16, name, size=11)
    svg.text(x0 + w / 2, y0 + h + 34, xlabel, size=12)
    if ref is not None and ref[0] <= ymax:
        svg.line(x0, y(ref[0]), x0 + w, y(ref[0]), "#c00", 1.5, "6,4")
        svg.text(x0 + w - 4, y(ref[0]) - 4, ref[1], size=10, anchor="end", color="#c00")


def plot_history(data, stem, out):
    res = data["results"]
    configs = []
    for r in res:
        if r["config"] not in configs:
            configs.append(r["config"])
    def val(cfg, cache, key):
        for r in res:
            if r["config"] == cfg and r["cache"] == cache:
                return r[key]
        return None
    series = ["cache on", "cache off"]
    values = [[val(c, True, "median_ms") for c in configs], [val(c, False, "median_ms") for c in configs]]
    whisk = [[val(c, True, "p90_ms") for c in configs], [val(c, False, "p90_ms") for c in configs]]
    top = nice_max(max(v for row in whisk + values for v in row if v is not None))
    svg = Svg(860, 430)
    env = data.get("environment", data)
    bar_panel(
        svg, 80, 50, 620, 300, configs, series, values, whisk, top,
        "ms per request (server side)", "history configuration",
        f"bench history ({data.get('preset')}, {env.get('build')} build, {env.get('threads')} threads): median, whisker p90",
    )
    legend(svg, 720, 70, [(s, PALETTE[i], None, "box") for i, s in enumerate(series)])
    svg.save(os.path.join(out, f"{stem}.svg"))


def plot_serve(data, stem, out):
    res = data["results"]
    transports = []
    sessions = []
    for r in res:
        if r["transport"] not in transports:
            transports.append(r["transport"])
        if r["sessions"] not in sessions:
            sessions.append(r["sessions"])
    sessions.sort()
    modes = [m for m in (True, False) if any(r["batching"] == m for r in res)]
    def find(t, s, b):
        for r in res:
            if r["transport"] == t and r["sessions"] == s and r["batching"] == b:
                return r
        return None
    env = data.get("environment", {})
    sub = f"{data.get('preset')} model, {env.get('build')} build, {env.get('threads')} threads, {env.get('cpus')} CPUs"

    # Overhead: median bars, p99 whiskers, one panel per batching mode.
    svg = Svg(60 + 470 * len(modes) + 120, 440)
    allv = []
    panels = []
    for b in modes:
        med = [[(find(t, s, b) or {}).get("overhead", {}).get("median_ms") for s in sessions] for t in transports]
        p99 = [[(find(t, s, b) or {}).get("overhead", {}).get("p99_ms") for s in sessions] for t in transports]
        panels.append((b, med, p99))
        allv += [v for row in med + p99 for v in row if v is not None]
    top = nice_max(max(allv + [1.0]))
    for i, (b, med, p99) in enumerate(panels):
        bar_panel(
            svg, 80 + i * 470, 60, 400, 300, [str(s) for s in sessions], transports, med, p99, top,
            "overhead per request (ms)", "concurrent sessions",
            f"batching {'on' if b else 'off'}: round trip − engine time", ref=(1.0, "1 ms target"),
        )
    svg.text(svg.w / 2, 20, f"bench serve: server overhead, median (bar) and p99 (whisker); {sub}", size=13, weight="bold")
    legend(svg, svg.w - 110, 80, [(t, PALETTE[i], None, "box") for i, t in enumerate(transports)])
    svg.save(os.path.join(out, f"{stem}-overhead.svg"))

    # Round trip and engine time, medians, per transport and sessions.
    svg = Svg(60 + 470 * len(modes) + 150, 440)
    allv = []
    panels = []
    for b in modes:
        vals, whisk = [], []
        for t in transports:
            vals.append([(find(t, s, b) or {}).get("round_trip", {}).get("median_ms") for s in sessions])
            whisk.append([(find(t, s, b) or {}).get("round_trip", {}).get("p99_ms") for s in sessions])
        panels.append((b, vals, whisk))
        allv += [v for row in vals + whisk for v in row if v is not None]
    top = nice_max(max(allv + [1.0]))
    for i, (b, vals, whisk) in enumerate(panels):
        x0 = 80 + i * 470
        bar_panel(
            svg, x0, 60, 400, 300, [str(s) for s in sessions], transports, vals, whisk, top,
            "round trip per request (ms)", "concurrent sessions",
            f"batching {'on' if b else 'off'}",
        )
    svg.text(svg.w / 2, 20, f"bench serve: client round trip, median (bar) and p99 (whisker); {sub}", size=13, weight="bold")
    legend(svg, svg.w - 140, 80, [(t, PALETTE[i], None, "box") for i, t in enumerate(transports)])
    svg.save(os.path.join(out, f"{stem}-round-trip.svg"))

    # Throughput and batch size against sessions: lines.
    svg = Svg(1000, 440)
    for panel, (key, label, title) in enumerate([
        ("throughput_chunks_per_s", "chunks per second (all sessions)", "throughput"),
        ("batch", "mean batch size seen per request", "batch size"),
    ]):
        x0, y0, w, h = 80 + panel * 430, 60, 340, 300
        def value(r):
            if r is None:
                return None
            return r["batch_size"]["mean_per_request"] if key == "batch" else r[key]
        vals = [value(find(t, s, b)) for t in transports for s in sessions for b in modes]
        top = nice_max(max([v for v in vals if v is not None] + [1.0]))
        svg.text(x0 + w / 2, y0 - 10, title, size=13, weight="bold")
        y = axes(svg, x0, y0, w, h, top, label)
        xs = {s: x0 + (i + 0.5) * w / len(sessions) for i, s in enumerate(sessions)}
        for s in sessions:
            svg.text(xs[s], y0 + h + 16, str(s), size=11)
        svg.text(x0 + w / 2, y0 + h + 34, "concurrent sessions", size=12)
        for ti, t in enumerate(transports):
            for b in modes:
                pts = [(xs[s], y(value(find(t, s, b)))) for s in sessions if value(find(t, s, b)) is not None]
                color = PALETTE[ti % len(PALETTE)]
                svg.polyline(pts, color, 2, None if b else "6,4")
                for px, py in pts:
                    svg.circle(px, py, 3, color)
    items = [(t, PALETTE[i], None, "line") for i, t in enumerate(transports)]
    items += [("batching on", "#555", None, "line"), ("batching off", "#555", "6,4", "line")]
    legend(svg, 880, 80, items)
    svg.text(svg.w / 2, 20, f"bench serve: throughput and batching; {sub}", size=13, weight="bold")
    svg.save(os.path.join(out, f"{stem}-throughput.svg"))


def plot_memory(data, stem, out):
    res = sorted(data["results"], key=lambda r: r["sessions"])
    groups = [str(r["sessions"]) for r in res]
    mib = 1024 * 1024
    svg = Svg(1120, 440)
    # Left: resident memory per session (above the ready server).
    series = ["RSS / session, idle", "RSS / session, active", "engine accounting (active)", "retention prediction"]
    vals = [
        [r["rss_bytes_per_session"]["idle"] / 1024 for r in res],
        [r["rss_bytes_per_session"]["active"] / 1024 for r in res],
        [r["engine_bytes_held_per_session"]["active"] / 1024 for r in res],
        [((r.get("predicted_per_session") or {}).get("bytes") or 0) / 1024 for r in res],
    ]
    top = nice_max(max(v for row in vals for v in row))
    bar_panel(
        svg, 80, 60, 460, 300, groups, series, vals, None, top,
        "KiB per session", "sessions", "bytes per session",
    )
    # Right: whole-process RSS.
    states = [("server ready", "server_ready"), ("N idle", "idle"), ("N active", "active")]
    vals2 = [[r["rss_kib"][k] * 1024 / mib for r in res] for _, k in states]
    top2 = nice_max(max(v for row in vals2 for v in row))
    bar_panel(
        svg, 620, 60, 260, 300, groups, [s for s, _ in states], vals2, None, top2,
        "resident memory (MiB)", "sessions", "process VmRSS",
    )
    svg.text(svg.w / 2, 20, f"bench memory ({data.get('preset')}, {data.get('frame_size')} px {data.get('encoding')} frames, {data.get('cameras')} cameras)", size=13, weight="bold")
    svg.text(910, 72, "left panel:", size=11, anchor="start", weight="bold")
    legend(svg, 910, 92, [(s, PALETTE[i], None, "box") for i, s in enumerate(series)])
    svg.text(910, 190, "right panel:", size=11, anchor="start", weight="bold")
    legend(svg, 910, 210, [(s, PALETTE[i], None, "box") for i, (s, _) in enumerate(states)])
    svg.save(os.path.join(out, f"{stem}.svg"))


def kind(data):
    res = data.get("results") or [{}]
    r = res[0]
    if "config" in r:
        return "history"
    if "transport" in r:
        return "serve"
    if "rss_kib" in r:
        return "memory"
    return None


def main(argv):
    out = None
    if "--out" in argv:
        i = argv.index("--out")
        out = argv[i + 1]
        argv = argv[:i] + argv[i + 2:]
    paths = argv
    if not paths:
        root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "bench")
        paths = sorted(os.path.join(root, p) for p in os.listdir(root) if p.endswith(".json"))
    for p in paths:
        with open(p, encoding="utf-8") as f:
            data = json.load(f)
        stem = os.path.splitext(os.path.basename(p))[0]
        dest = out or os.path.dirname(os.path.abspath(p))
        k = kind(data)
        if k == "history":
            plot_history(data, stem, dest)
        elif k == "serve":
            plot_serve(data, stem, dest)
        elif k == "memory":
            plot_memory(data, stem, dest)
        else:
            print(f"skipping {p}: not a bench result", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
