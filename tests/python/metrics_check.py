"""Fetches /metrics and parses it with prometheus_client's OpenMetrics
parser (an independent implementation of the format); checks that every
metric the server advertises is present and well-formed. Prints JSON."""

import argparse
import json
import sys
import urllib.request

from prometheus_client.openmetrics.parser import text_string_to_metric_families

EXPECTED = {
    "fibvla_stage_duration_seconds": "histogram",
    "fibvla_transport_round_trip_seconds": "histogram",
    "fibvla_requests": "counter",
    "fibvla_chunks": "counter",
    "fibvla_cache_frames": "counter",
    "fibvla_cache_pairs": "counter",
    "fibvla_observations": "counter",
    "fibvla_dropped_client_gone": "counter",
    "fibvla_overloaded": "counter",
    "fibvla_sessions": "gauge",
    "fibvla_queue_depth": "gauge",
    "fibvla_batch_size": "histogram",
    "fibvla_last_batch_size": "gauge",
}
STAGES = {"queue", "preprocess", "vision", "prefix", "denoise", "total"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", required=True)
    args = ap.parse_args()
    with urllib.request.urlopen(args.url, timeout=10) as r:
        ctype = r.headers.get("Content-Type", "")
        text = r.read().decode()
    families = {f.name: f for f in text_string_to_metric_families(text)}
    problems = []
    for name, kind in EXPECTED.items():
        f = families.get(name)
        if f is None:
            problems.append(f"missing {name}")
        elif f.type != kind:
            problems.append(f"{name} is a {f.type}, expected {kind}")
        if not name.startswith("fibvla_"):
            problems.append(f"{name} lacks the prefix")
    stage = families.get("fibvla_stage_duration_seconds")
    seen_stages = set()
    if stage:
        for s in stage.samples:
            if s.name.endswith("_bucket"):
                seen_stages.add(s.labels["stage"])
        # Buckets are cumulative and end at +Inf == count.
        for st in seen_stages:
            buckets = [s for s in stage.samples if s.name.endswith("_bucket") and s.labels["stage"] == st]
            counts = [b.value for b in buckets]
            if counts != sorted(counts):
                problems.append(f"stage {st}: buckets not cumulative")
            inf = [b.value for b in buckets if b.labels["le"] == "+Inf"]
            count = [s.value for s in stage.samples if s.name.endswith("_count") and s.labels["stage"] == st]
            if inf != count:
                problems.append(f"stage {st}: +Inf bucket {inf} != count {count}")
            les = [float(b.labels["le"]) for b in buckets if b.labels["le"] != "+Inf"]
            if min(les) > 1e-4 or max(les) < 10:
                problems.append(f"stage {st}: buckets do not span sub-millisecond to seconds")
    if seen_stages != STAGES:
        problems.append(f"stages {sorted(seen_stages)} != {sorted(STAGES)}")
    chunks = sum(s.value for s in families["fibvla_chunks"].samples) if "fibvla_chunks" in families else 0
    print(json.dumps({"families": sorted(families), "content_type": ctype, "chunks": chunks, "problems": problems}))
    sys.exit(1 if problems else 0)


if __name__ == "__main__":
    main()
