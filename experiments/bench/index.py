"""experiments/results/README.md: every results folder with its date, commit, command,
the machine's speed that day and its headline, written from the folders' benchmark.json.

    python -m experiments.bench.index

The date and commit are those of the commit that added the folder (git log); the
machine-speed index is vanilla NeRF's median seconds per step where the run has vanilla
(shared machines drift: compare runs only through ratios made inside one run).
"""

from __future__ import annotations

import json
import os
import subprocess
from typing import Dict, List

from experiments.bench.configs import ROOT

RESULTS = os.path.join(ROOT, "experiments", "results")
# folders whose question a later run answers better: folder -> what to read instead
# folders removed from the tree once a later result answered their question: git history
# keeps them (`git show <commit>:experiments/results/<folder>/benchmark.md`, the commit
# the index names)
SUPERSEDED = {
    "lego-budget": "lego-budget-15m (same 15-minute budget, newer defaults, 25-view finals)",
    "lego-budget-warmup": "lego-budget-warmup-bf16",
    "lego-budget-warmup-5m": "lego-budget-warmup-bf16-5m",
    "lego": "the budget runs (made before the learning rate decayed over the run)",
    "lego-mixed_bfloat16": "docs/precision.md (the encoding has since moved to float32)",
    "lego-converge-partial": "lego-converge-3840 (the same study, further on)",
    "lego-budget-15m": "lego-budget-15m-hash (the same budget with the hash field beside)",
    "lego-converge-3840": "lego-converge (the same study, to its end at 6096 s)",
    "embedded-converge-3048": "embedded-converge (the same budget on both cores: 20424 "
                              "steps for pool 1 where this had 13154)",
    "lego-hash-profile": "roofline (the same step's parts, before and after the C++ ops)",
    "lego-hierarchical-500": "lego-hierarchical (the same study, to 1000 steps, with its "
                             "25-view finals)",
    "lego-hierarchical-converge-interim": "lego-auto-hierarchical-converge (the same study, "
                                          "to the end of its schedule at 6096 s)",
}
# folders kept in the tree that a later folder extends (the same runs, resumed further)
EXTENDED = {
    "lego-hierarchical-budget-45m": "lego-hierarchical-budget-47m (the same runs resumed "
                                    "and extended to 47 minutes, so that the pooled run "
                                    "passes 5000 steps)",
}


def added_in(folder: str) -> str:
    """'<short commit> <date>' of the commit that added the folder, or '-'."""
    out = subprocess.run(["git", "log", "--diff-filter=A", "--format=%h %ad", "--date=short",
                          "--", folder], cwd=ROOT, capture_output=True, text=True).stdout
    lines = out.strip().splitlines()
    return lines[-1] if lines else "-"


def headline(report: Dict) -> str:
    """Each run's final test PSNR (and the views it was scored on)."""
    views = len(report["config"].get("eval_indices", []))
    parts = []
    for r in report["runs"]:
        final = r.get("final_views") or r["final"]
        n = final.get("num_images", views)
        parts.append(f"{r['method']} {final['psnr']:.2f} dB")
    return ", ".join(parts) + f" ({n} test views)"


def other_study(name: str) -> List[str]:
    """The row of a folder written by another experiment script (its <stem>.json holds
    the command, its <stem>.md the tables), if it has one."""
    folder = os.path.join(RESULTS, name)
    if not os.path.isdir(folder):
        return []
    for fn in sorted(os.listdir(folder)):
        stem, ext = os.path.splitext(fn)
        md = os.path.join(folder, stem + ".md")
        if ext != ".json" or not os.path.isfile(md):
            continue
        with open(os.path.join(folder, fn)) as f:
            report = json.load(f)
        if "command" in report:
            return [f"| [{name}]({name}/{stem}.md) | {added_in(folder)} | "
                    f"`{report['command']}` | - | tables in {stem}.md |"]
    return []


def removed_rows() -> List[str]:
    """The superseded folders git history keeps: where to read each, and its successor."""
    out = []
    for name, successor in sorted(SUPERSEDED.items()):
        if os.path.isdir(os.path.join(RESULTS, name)):
            continue
        added = added_in(os.path.join(RESULTS, name))
        show = (f"`git show {added.split()[0]}:experiments/results/{name}/benchmark.md`"
                if added != "-" else "-")
        out.append(f"| {name} | {added} | {show} | {successor} |")
    return out


def rows() -> List[str]:
    out = []
    for name in sorted(os.listdir(RESULTS)):
        path = os.path.join(RESULTS, name, "benchmark.json")
        if not os.path.isfile(path):
            out += other_study(name)
            continue
        with open(path) as f:
            report = json.load(f)
        vanilla = next((r for r in report["runs"] if r["method"] == "vanilla"), None)
        speed = "-" if vanilla is None else f"{vanilla['seconds_per_step']:.3f}"
        successor = SUPERSEDED.get(name) or EXTENDED.get(name)
        note = f" **Superseded**: see {successor}." if successor else ""
        out.append(f"| [{name}]({name}/benchmark.md) | {added_in(os.path.join(RESULTS, name))} "
                   f"| `{report['command']}` | {speed} | {headline(report)}.{note} |")
    return out


def main() -> None:
    lines = ["# Results", "",
             "Every folder here was written by `experiments/benchmark.py` (its benchmark.md "
             "holds the figure, the tables and the exact command) or by another script of "
             "`experiments/` (named in its command); this index is written by "
             "`python -m experiments.bench.index`. Date and commit: the commit that added the "
             "folder. Speed: vanilla NeRF's median seconds per step that day, a measure of how "
             "fast the shared machine ran (compare runs only through ratios inside one run).",
             "", "| folder | commit, date | command | vanilla s/step | headline |",
             "|---|---|---|---|---|"] + rows()
    removed = removed_rows()
    if removed:
        lines += ["", "## Superseded, kept by git history", "",
                  "Removed from the tree once a later result answered the same question; "
                  "each is read back with the command shown (the commit that added it).", "",
                  "| folder | commit, date | read it with | see instead |", "|---|---|---|---|"
                  ] + removed
    with open(os.path.join(RESULTS, "README.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print(f"wrote {os.path.join(RESULTS, 'README.md')}")


if __name__ == "__main__":
    main()
