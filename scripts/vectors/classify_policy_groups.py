#!/usr/bin/env python3
"""Print the label groups of config/map_update_policy.toml with their ImageNet class names
(markdown, for docs/classify.md), and check that no class is in two groups."""
import pathlib
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[2]
labels = (ROOT / "models" / "imagenet1k_labels.txt").read_text().splitlines()
policy = tomllib.loads((ROOT / "config" / "map_update_policy.toml").read_text())
seen = {}
for group in policy["group"]:
    members = [i for a, b in group.get("ranges", []) for i in range(a, b + 1)] + group.get("indices", [])
    for i in members:
        if i in seen and seen[i] != group["name"]:
            sys.exit(f"class {i} ({labels[i]}) in {seen[i]} and {group['name']}")
        seen[i] = group["name"]
    names = ", ".join(f"{i} {labels[i]}" for i in sorted(set(members)))
    if group.get("ranges") and not group.get("indices"):
        a, b = group["ranges"][0]
        names = f"{a}-{b} ({labels[a]} ... {labels[b]})"
    print(f"| {group['name']} | {group['action']} | {len(set(members))} | {names} |")
