#!/usr/bin/env python3
"""Turns the cells of scripts/rtc-sweep.sh into a table and SVG charts.

Standard library only. Usage:

    scripts/plot-rtc-sweep.py docs/rtc-sweep

Reads <dir>/<env>-<mode>-<ms>ms.json (one `fibvla-sim eval --json` report
of a virtual-clock run each), writes <dir>/table.md (success with its 95 %
interval, time to success, paused steps, |Δa| and jerk at chunk boundaries)
and <dir>/<env>-success.svg, <dir>/<env>-boundary.svg.
"""

import glob
import importlib.util
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
spec = importlib.util.spec_from_file_location("plot_bench", os.path.join(HERE, "plot-bench.py"))
plot_bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(plot_bench)
Svg, PALETTE, nice_max, fmt = plot_bench.Svg, plot_bench.PALETTE, plot_bench.nice_max, plot_bench.fmt

MODES = ["sync", "index", "weighted_average", "rtc"]
LABELS = {
    "sync": "synchronous",
    "index": "async, index join",
    "weighted_average": "async, weighted_average",
    "rtc": "async, RTC",
}


def load(directory):
    cells = {}
    for path in glob.glob(os.path.join(directory, "*-*ms.json")):
        m = re.match(r"(.+)-(sync|index|weighted_average|rtc|latest_only|average|conservative)-(\d+)ms\.json$",
                     os.path.basename(path))
        if not m:
            continue
        env, mode, ms = m.group(1), m.group(2), int(m.group(3))
        with open(path) as f:
            cells[(env, mode, ms)] = json.load(f)
    return cells


def pct(x):
    return f"{100 * x:.1f}"


def table(cells, env):
    rows = [
        "| latency | execution | success [95 % CI] | time to success p50 (s) | paused steps / episode | d p50 (steps) | boundary |Δa| mean / p99 | boundary jerk mean / p99 | superseded |",
        "|---:|---|---|---:|---:|---:|---|---|---:|",
    ]
    for ms in sorted({k[2] for k in cells if k[0] == env}):
        for mode in MODES:
            r = cells.get((env, mode, ms))
            if r is None:
                continue
            b = r["boundary"]
            t = r.get("time_to_success_s")
            rows.append(
                f"| {ms} ms | {LABELS[mode]} | {pct(r['success_rate'])} % [{pct(r['success_ci95'][0])}, {pct(r['success_ci95'][1])}] "
                f"| {t['p50']:.2f} | {r['paused_steps_per_episode']:.1f} | {r['delay_steps']['p50']:.0f} "
                f"| {b['delta_mean']:.3f} / {b['delta_p99']:.3f} | {b['jerk_mean']:.3f} / {b['jerk_p99']:.3f} | {r['superseded']} |"
                if t else
                f"| {ms} ms | {LABELS[mode]} | {pct(r['success_rate'])} % [{pct(r['success_ci95'][0])}, {pct(r['success_ci95'][1])}] "
                f"| – | {r['paused_steps_per_episode']:.1f} | {r['delay_steps']['p50']:.0f} "
                f"| {b['delta_mean']:.3f} / {b['delta_p99']:.3f} | {b['jerk_mean']:.3f} / {b['jerk_p99']:.3f} | {r['superseded']} |"
            )
    return "\n".join(rows)


def line_chart(cells, env, value, title, ylabel, path, band=None, ymax=None):
    W, H, L, R, T, B = 640, 380, 70, 190, 40, 50
    svg = Svg(W, H)
    lat = sorted({k[2] for k in cells if k[0] == env})
    if not lat:
        return
    xmax = max(lat) or 1
    vals = [value(r) for k, r in cells.items() if k[0] == env]
    top = ymax if ymax is not None else nice_max(max(vals + [1e-9]))
    x = lambda ms: L + (W - L - R) * ms / xmax
    y = lambda v: T + (H - T - B) * (1 - v / top)
    svg.text(W / 2, 22, title, size=14, weight="bold")
    for i in range(6):
        v = top * i / 5
        svg.add(f"<line x1='{L}' x2='{W - R}' y1='{y(v):.1f}' y2='{y(v):.1f}' stroke='#ddd'/>")
        svg.text(L - 6, y(v) + 4, fmt(v), size=11, anchor="end")
    for ms in lat:
        svg.text(x(ms), H - B + 18, f"{ms}", size=11)
    svg.text((L + W - R) / 2, H - 12, "injected model latency (ms)", size=12)
    svg.text(16, (T + H - B) / 2, ylabel, size=12, rotate=-90)
    for i, mode in enumerate(MODES):
        pts = [(ms, cells[(env, mode, ms)]) for ms in lat if (env, mode, ms) in cells]
        if not pts:
            continue
        color = PALETTE[i % len(PALETTE)]
        if band:
            for ms, r in pts:
                lo, hi = band(r)
                svg.add(f"<line x1='{x(ms):.1f}' x2='{x(ms):.1f}' y1='{y(lo):.1f}' y2='{y(hi):.1f}' stroke='{color}' stroke-width='2' opacity='0.5'/>")
        d = " ".join(f"{x(ms):.1f},{y(value(r)):.1f}" for ms, r in pts)
        svg.add(f"<polyline points='{d}' fill='none' stroke='{color}' stroke-width='2'/>")
        for ms, r in pts:
            svg.add(f"<circle cx='{x(ms):.1f}' cy='{y(value(r)):.1f}' r='3' fill='{color}'/>")
        svg.add(f"<line x1='{W - R + 12}' x2='{W - R + 30}' y1='{T + 18 * i + 6}' y2='{T + 18 * i + 6}' stroke='{color}' stroke-width='3'/>")
        svg.text(W - R + 36, T + 18 * i + 10, LABELS[mode], size=11, anchor="start")
    svg.save(path)


def main():
    directory = sys.argv[1] if len(sys.argv) > 1 else "docs/rtc-sweep"
    cells = load(directory)
    envs = sorted({k[0] for k in cells})
    out = []
    for env in envs:
        hz = next(r["hz"] for k, r in cells.items() if k[0] == env)
        n = next(r["episodes"] for k, r in cells.items() if k[0] == env)
        out.append(f"### {env}, {hz:g} Hz, {n} unseen episodes per cell\n\n{table(cells, env)}\n")
        line_chart(cells, env, lambda r: 100 * r["success_rate"], f"{env}: success vs model latency ({hz:g} Hz)",
                   "success (%)", os.path.join(directory, f"{env}-success.svg"),
                   band=lambda r: (100 * r["success_ci95"][0], 100 * r["success_ci95"][1]), ymax=100)
        line_chart(cells, env, lambda r: r["boundary"]["delta_mean"], f"{env}: |Δa| at chunk boundaries",
                   "mean |Δa| (action units)", os.path.join(directory, f"{env}-boundary.svg"))
    with open(os.path.join(directory, "table.md"), "w") as f:
        f.write("\n".join(out))
    print("\n".join(out))


if __name__ == "__main__":
    main()
