#!/usr/bin/env python3
"""Prints the README's shell-game table from models/shell-game/*/
(training.json written by `fibvla train`, probe.json by `fibvla-sim probe
--json`, eval.json by `fibvla-sim eval --json`, each checkpoint served as
its fibvla.json says; eval-noise1.json, where kept, the same evaluation with
the starting noise at scale 1)."""
import json
import pathlib
import sys

root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "models/shell-game")


def pct(rate, ci=None):
    s = f"{rate * 100:.1f} %"
    if ci:
        s += f" [{ci[0] * 100:.1f}, {ci[1] * 100:.1f}]"
    return s


rows = []
variants = [("fibvla-64-refine", "FibVLA at 64 px: `fibvla-64-finetune` fine-tuned again by the same recipe on 4 000 new episodes (pushes without DART), 24 k steps in all (the default model)"),
            ("pi0-64-refine", "pi0 (no history) at 64 px, the same four stages and steps as `fibvla-64-refine`"),
            ("wo-cte-64-refine", "w/o CTE (state history only) at 64 px, the same four stages and steps as `fibvla-64-refine`"),
            ("wo-sampling-64-refine", "w/o sampling (CTE over a dense window of 8, state history) at 64 px, the same four stages and steps as `fibvla-64-refine`"),
            ("fibvla-64-finetune", "FibVLA at 64 px: `fibvla-64-curriculum` fine-tuned 4 k steps on pushes without DART at 2e-4, 20 k steps in all"),
            ("pi0-64-finetune", "pi0 (no history) at 64 px, the same three stages and steps as `fibvla-64-finetune`"),
            ("wo-cte-64-finetune", "w/o CTE (state history only) at 64 px, the same three stages and steps as `fibvla-64-finetune`"),
            ("wo-sampling-64-finetune", "w/o sampling (CTE over a dense window of 8, state history) at 64 px, the same three stages and steps as `fibvla-64-finetune`"),
            ("fibvla-64-curriculum", "FibVLA at 64 px, DART + pushes, then pushes without DART"),
            ("pi0-64-curriculum", "pi0 (no history) at 64 px, the same stages and steps as `fibvla-64-curriculum`"),
            ("wo-cte-64-curriculum", "w/o CTE (state history only) at 64 px, the same stages and steps as `fibvla-64-curriculum`"),
            ("wo-sampling-64-curriculum", "w/o sampling (CTE over a dense window of 8, state history) at 64 px, the same stages and steps as `fibvla-64-curriculum`"),
            ("fibvla-curriculum", "FibVLA, continued on pushes, no DART, holds"),
            ("pi0-curriculum", "pi0 (no history), the same stages and steps as `fibvla-curriculum`"),
            ("wo-cte-curriculum", "w/o CTE (state history only), the same stages and steps"),
            ("wo-sampling-curriculum", "w/o sampling (CTE over a dense window), the same stages and steps"),
            ("fibvla-64", "FibVLA at 64 px, DART + pushes, from scratch"),
            ("pi0-64", "pi0 (no history) at 64 px, the same data, recipe and steps as `fibvla-64`"),
            ("wo-cte-64", "w/o CTE (state history only) at 64 px, the same data, recipe and steps as `fibvla-64`"),
            ("wo-sampling-64", "w/o sampling (CTE over a dense window of 8, state history) at 64 px, the same data, recipe and steps as `fibvla-64`"),
            ("fibvla", "FibVLA (Fibonacci K, CTE, state history)"),
            ("wo-cte", "w/o CTE (state history only)"),
            ("wo-sampling", "w/o sampling (CTE over a dense window, same N)"),
            ("pi0", "pi0 (no history)")]
# Each variant, then its earlier checkpoints (`<variant>-8k`) where kept.
for variant, label in [v for name, label in variants
                       for v in [(name, label), (f"{name}-8k", f"{label}, at 8 k steps")]]:
    d = root / variant
    if not d.exists():
        continue
    try:
        t = json.loads((d / "training.json").read_text())
        e = json.loads((d / "eval.json").read_text())
    except FileNotFoundError as err:
        print(f"missing {err.filename}", file=sys.stderr)
        continue
    sampled = d / "eval-noise1.json"
    s1 = json.loads(sampled.read_text()) if sampled.exists() else None
    sampled_cell = pct(s1["success_rate"], s1["success_ci95"]) if s1 else "–"
    probe = d / "probe.json"
    p = json.loads(probe.read_text()) if probe.exists() else None
    probe_cells = (
        f"{pct(p['decision_nearest_cued'])} | {pct(p['swap_follow_rate'])} "
        f"(shift {p['swap_shift_median']:.3f}) | {pct(p['hold_within_cued'])}"
        if p else "– | – | –")
    rows.append(
        f"| `{variant}` | {label} | **{pct(e['success_rate'], e['success_ci95'])}** "
        f"| {e['successes']}/{e['episodes']} | {sampled_cell} | {probe_cells} "
        f"| {t['steps_done']} | {t['seconds'] / 60:.0f} min | {t['final_loss']:.3f} |")
print("| variant | history | success (95 % CI) | episodes | sampled (noise scale 1) "
      "| probe: decision = cued | cue-swap follow (median shift) | hold at t = 30 "
      "| steps | training time | final loss |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
print("\n".join(rows))
