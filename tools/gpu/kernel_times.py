#!/usr/bin/env python3
"""Summarises an `ncu --csv --metrics gpu__time_duration.sum` log: one line per kernel launch
(order, duration in us, short name), then the total and the time per kernel family.
--from-last REGEX keeps only the launches from the last one whose name matches REGEX (the first
kernel of a pass) to the end: one steady-state pass out of a log of many."""
import argparse
import collections
import csv
import re


def short(name):
    name = name.split("(")[0]
    for prefix in ("void ", "riskstar::cuda::", "(anonymous namespace)::"):
        name = name.replace(prefix, "")
    return name[:70]


def main(path, from_last=None):
    rows = []
    with open(path) as f:
        lines = [line for line in f if line.startswith('"')]
    for rec in csv.DictReader(lines):
        if rec.get("Metric Name") != "gpu__time_duration.sum":
            continue
        value = float(rec["Metric Value"].replace(",", ""))
        unit = rec.get("Metric Unit", "ns")
        us = value / 1e3 if unit == "nsecond" or unit == "ns" else (value if unit == "usecond" else value * 1e3)
        rows.append((int(rec["ID"]), us, short(rec["Kernel Name"])))
    if not rows:
        print(f"{path}: no kernel timings (see the .err file beside it)")
        return
    if from_last:
        starts = [i for i, row in enumerate(rows) if re.search(from_last, row[2])]
        if not starts:
            print(f"{path}: no launch matches {from_last!r}")
            return
        rows = rows[starts[-1]:]
    families = collections.defaultdict(float)
    for i, us, name in rows:
        print(f"{i:4d} {us:9.2f} us  {name}")
        families[name.split("<")[0]] += us
    print(f"total {sum(r[1] for r in rows):.1f} us over {len(rows)} launches")
    for name, us in sorted(families.items(), key=lambda kv: -kv[1]):
        print(f"  {us:9.1f} us  {name}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("csv")
    parser.add_argument("--from-last", metavar="REGEX")
    arguments = parser.parse_args()
    main(arguments.csv, arguments.from_last)
