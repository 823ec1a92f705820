#!/usr/bin/env python3
"""Prints the README's shell-game table from models/shell-game/*/
(training.json written by `fibvla train`, eval.json by `fibvla-sim eval --json`)."""
import json
import pathlib
import sys

root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "models/shell-game")
rows = []
for variant, label in [("fibvla", "FibVLA (Fibonacci K, CTE, state history)"),
                       ("wo-cte", "w/o CTE (state history only)"),
                       ("wo-sampling", "w/o sampling (CTE over a dense window, same N)"),
                       ("pi0", "pi0 (no history)")]:
    d = root / variant
    try:
        t = json.loads((d / "training.json").read_text())
        e = json.loads((d / "eval.json").read_text())
    except FileNotFoundError as err:
        print(f"missing {err.filename}", file=sys.stderr)
        continue
    lo, hi = e["success_ci95"]
    rows.append(
        f"| `{variant}` | {label} | **{e['success_rate'] * 100:.1f} %** [{lo * 100:.1f}, {hi * 100:.1f}] "
        f"| {e['successes']}/{e['episodes']} | {t['seconds'] / 60:.1f} min | {t['final_loss']:.3f} "
        f"| {e['server_latency_ms']['p50']:.1f} / {e['server_latency_ms']['p99']:.1f} ms |")
print("| variant | history | success (95 % CI) | episodes | training time | final loss | server latency p50 / p99 |")
print("| --- | --- | --- | --- | --- | --- | --- |")
print("\n".join(rows))
