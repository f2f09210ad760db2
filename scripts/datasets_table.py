"""Render data/summary.jsonl (from scripts/make_data.sh) as a markdown table."""

import json
import sys

rows = [json.loads(line) for line in open(sys.argv[1])]
print("| env | level | transitions | episodes | normalised return mean | min | max | generation time (s) |")
print("|---|---|---|---|---|---|---|---|")
for r in rows:
    m = r.get("metadata", {})
    print(
        f"| {r['env']} | {m.get('level', '?')} | {r['transitions']:,} | {r['episodes']:,} | "
        f"{r['normalized_mean']:.1f} | "
        f"{r['normalized_min']:.1f} | {r['normalized_max']:.1f} | {r['seconds']:.0f} |"
    )
