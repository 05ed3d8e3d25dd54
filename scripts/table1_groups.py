#!/usr/bin/env python3
"""Joins the two groups of Table 1 that `scripts/evaluate.sh` flies into REPORT/table.md:
    python3 scripts/table1_groups.py REPORT
REPORT/offline/table.md (the paper's protocol) and REPORT/onpolicy/table.md (the on-policy
protocol) are `gril-pilot eval` reports; their rows are named here by method and by the file
each flew (the two GRIL files of the on-policy group share a method and a file name)."""
from __future__ import annotations

import sys
from pathlib import Path

NAMES = {"gril": "GRIL", "bc": "BC", "agil": "AGIL", "cgl": "BC+CGL", "expert": "expert (demonstrator)"}
GROUPS = [("offline", "paper's protocol: offline, single frame (models/offline/)"),
          ("onpolicy", "on-policy protocol (DAgger rounds, context input)")]


def cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def read_group(md: Path):
    """(task column headers, [(label, cells)], {label: (file, sha256)}) of one eval's table.md."""
    lines = md.read_text().splitlines()
    head = next(i for i, l in enumerate(lines) if l.startswith("| Method |"))
    header = cells(lines[head])[1:]
    rows = []
    for l in lines[head + 2:]:
        if not l.startswith("|"):
            break
        c = cells(l)
        rows.append((c[0], c[1:]))
    files = {}
    if "## Models" in lines:
        i = lines.index("## Models")
        for l in lines[i + 1:]:
            if l.startswith("| ") and not l.startswith("| Method") and "`" in l:
                c = cells(l)
                files[c[0]] = (c[2].strip("`"), c[4].strip("`"))
    return header, rows, files


def row_name(group: str, label: str, files: dict) -> str:
    method = label.split(" ")[0]
    name = NAMES.get(method, method)
    path = files.get(label, ("", ""))[0].replace("\\", "/")
    if group != "onpolicy" or method != "gril" or not path or "/onpolicy/" in path:
        return name
    if path == "models/gril_int8.onnx" or path.endswith("/models/gril_int8.onnx"):
        return f"{name}, shipped (its own longer lineage)"
    # Any other GRIL file flown with the group (e.g. a candidate from a report's loop).
    return f"{name}, {'/'.join(path.split('/')[-2:])}"


def main(report: Path) -> int:
    out = ["# Table 1: closed-loop evaluation in two groups\n",
           "Each group's own report (details, trajectories, gaze, config) is in its folder: "
           "[offline/](offline/table.md), [onpolicy/](onpolicy/table.md). TCR: task completion "
           "rate, CR: collision rate, %, mean ± SE over the evaluation starts.\n"]
    header = None
    body, models = [], []
    for group, title in GROUPS:
        md = report / group / "table.md"
        if not md.is_file():
            print(f"table1_groups: {md} is missing", file=sys.stderr)
            return 1
        h, rows, files = read_group(md)
        if header is None:
            header = h
        elif h != header:
            print(f"table1_groups: {md} has columns {h}, the first group {header}", file=sys.stderr)
            return 1
        body.append(f"| **{title}** |" + " |" * len(header))
        for label, c in rows:
            body.append(f"| {row_name(group, label, files)} | " + " | ".join(c) + " |")
        for label, (path, sha) in files.items():
            shown = f"`{sha[:16]}...`" if len(sha) == 64 else "-"
            models.append(f"| {group} | {row_name(group, label, files)} | `{path}` | {shown} |")
    out.append("| Method | " + " | ".join(header) + " |")
    out.append("|---|" + "---|" * len(header))
    out += body
    out += ["", "| group | row | file | sha256 |", "|---|---|---|---|"] + models
    (report / "table.md").write_text("\n".join(out) + "\n")
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        raise SystemExit(2)
    raise SystemExit(main(Path(sys.argv[1])))
