#!/usr/bin/env python3
"""Names every crate that two of the products' builds (`cargo build -p
fibvla`, `-p fibvla-client`, the same with its `synthetic` feature as for
its CLI, `-p fibvla-sim`, `-p fibvla-piper`) would build with different
features (each such crate, and everything above it, is compiled twice).
Exit 1 if there is one: add its features to unify/Cargo.toml. Only
registry crates count: the workspace's own (fibvla-client with or without
`synthetic`) are small and quick to build again."""
import itertools
import subprocess
import sys

BUILDS = {
    "fibvla": ["-p", "fibvla"],
    "fibvla-client": ["-p", "fibvla-client"],
    "fibvla-client/synthetic": ["-p", "fibvla-client", "--features", "synthetic"],
    "fibvla-sim": ["-p", "fibvla-sim"],
    "fibvla-piper": ["-p", "fibvla-piper"],
}


def features(args):
    out = subprocess.run(
        ["cargo", "tree", "--locked", *args, "-e", "normal,build",
         "--prefix", "none", "-f", "{p}|{f}"],
        check=True, capture_output=True, text=True).stdout
    found = {}
    for line in out.splitlines():
        if "|" not in line:
            continue
        name, feats = line.split("|", 1)
        name = name.replace(" (proc-macro)", "")
        if " (/" in name:
            continue
        feats = feats.replace(" (*)", "")
        found.setdefault(name, set()).update(f for f in feats.split(",") if f)
    return found


trees = {build: features(args) for build, args in BUILDS.items()}
failed = False
for a, b in itertools.combinations(BUILDS, 2):
    shared = sorted(trees[a].keys() & trees[b].keys())
    differ = [name for name in shared if trees[a][name] != trees[b][name]]
    for name in differ:
        print(f"{name}: {a} only {sorted(trees[a][name] - trees[b][name])}, "
              f"{b} only {sorted(trees[b][name] - trees[a][name])}")
    print(f"{a} and {b}: {len(shared)} shared crates, {len(differ)} with different features")
    failed |= bool(differ)
sys.exit(1 if failed else 0)
