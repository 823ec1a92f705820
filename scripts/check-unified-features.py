#!/usr/bin/env python3
"""Names every crate that `cargo build -p fibvla` and `cargo build -p
fibvla-client` would build with different features (each such crate, and
everything above it, is compiled twice). Exit 1 if there is one: add its
features to unify/Cargo.toml."""
import subprocess
import sys


def features(package):
    out = subprocess.run(
        ["cargo", "tree", "--locked", "-p", package, "-e", "normal,build",
         "--prefix", "none", "-f", "{p}|{f}"],
        check=True, capture_output=True, text=True).stdout
    found = {}
    for line in out.splitlines():
        if "|" not in line:
            continue
        name, feats = line.split("|", 1)
        name = name.replace(" (proc-macro)", "")
        feats = feats.replace(" (*)", "")
        found.setdefault(name, set()).update(f for f in feats.split(",") if f)
    return found


server, client = features("fibvla"), features("fibvla-client")
differ = [(name, sorted(server[name] - client[name]), sorted(client[name] - server[name]))
          for name in sorted(server.keys() & client.keys()) if server[name] != client[name]]
for name, only_server, only_client in differ:
    print(f"{name}: server only {only_server}, client only {only_client}")
print(f"{len(server.keys() & client.keys())} shared crates, {len(differ)} with different features")
sys.exit(1 if differ else 0)
