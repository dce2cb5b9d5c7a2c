"""The README's figures against the results JSON they quote, rounded as printed, so that
the two cannot drift apart: the headline table row by row, and each figure quoted inline
(QUOTED: the README's words around it, the folder, where the JSON holds it)."""
import json
import os
import re

import pytest

from conftest import ROOT

RESULTS = os.path.join(ROOT, "experiments", "results")
with open(os.path.join(ROOT, "README.md")) as _f:
    README = _f.read()


def report(folder: str) -> dict:
    with open(os.path.join(RESULTS, folder, "benchmark.json")) as f:
        return json.load(f)


def run(folder: str, method: str) -> dict:
    return next(r for r in report(folder)["runs"] if r["method"] == method)


def final(folder, method, key):
    return lambda: run(folder, method)["final_views"][key]


def converged(folder, method, key):
    return lambda: report(folder)["converge"]["runs"][method]["final"][key]


def same(printed: str, value: float) -> bool:
    """value rounded to printed's decimals reads as printed."""
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return f"{value:.{decimals}f}" == printed


# (regex on the README with one group per figure, [the figure's value in the JSON])
QUOTED = [
    (r"cheaper_hash \*\*([\d.]+) dB\*\*, SSIM ([\d.]+), LPIPS ([\d.]+) \(the NeRF paper",
     [final("fern-budget-15m", "cheaper_hash", k) for k in ("psnr", "ssim", "lpips_vgg")]),
    (r"cheaper_occ ([\d.]+), cheaper ([\d.]+), vanilla\s+([\d.]+) \(\[fern-budget-15m\]",
     [final("fern-budget-15m", m, "psnr") for m in ("cheaper_occ", "cheaper", "vanilla")]),
    (r"cheaper_hash \*\*([\d.]+) dB\*\* \(SSIM ([\d.]+)\), cheaper_occ ([\d.]+), cheaper "
     r"([\d.]+),\s+vanilla ([\d.]+) \(\[lego200-budget-15m\]",
     [final("lego200-budget-15m", "cheaper_hash", "psnr"),
      final("lego200-budget-15m", "cheaper_hash", "ssim")]
     + [final("lego200-budget-15m", m, "psnr") for m in ("cheaper_occ", "cheaper", "vanilla")]),
    (r"([\d.]+) dB after 5\s+minutes on 2 cores \(\[lego-hash-5m-native\]",
     [final("lego-hash-5m-native", "cheaper_hash", "psnr")]),
    (r"lego_100 ([\d.]+) -> ([\d.]+) s a step \(1.97-2.66x over the VM's spells\), fern "
     r"([\d.]+) -> ([\d.]+) \(\[lego-hash-600-march\]",
     [lambda f=f: run(f, "cheaper_hash")["seconds_per_step"]
      for f in ("lego-hash-600-ad7eac2-2", "lego-hash-600-march", "fern-hash-300-ad7eac2-2",
                "fern-hash-300-march")]),
    (r"both passes ends at ([\d.]+) dB against\s+vanilla's ([\d.]+) and the control's ([\d.]+)",
     [final("lego-hierarchical-budget-47m", m, "psnr")
      for m in ("h_cheaper", "h_vanilla", "h_equal_cost")]),
]
for _scene, _folder in (("lego_100", "lego-converge"), ("embedded", "embedded-converge")):
    QUOTED.append((
        rf"\| \[{_scene}\]\(experiments/results/{_folder}/benchmark.md\) \| (\d+) \| (\d+) / "
        r"(\d+) \| ([\d.]+) / ([\d.]+) \| ([\d.]+) / ([\d.]+) \| ([\d.]+) dB \| (\d+)% \|",
        [lambda f=_folder: report(f)["budget_seconds"],
         lambda f=_folder: report(f)["converge"]["runs"]["vanilla_occ"]["steps"],
         lambda f=_folder: report(f)["converge"]["runs"]["cheaper_occ"]["steps"],
         converged(_folder, "vanilla_occ", "psnr"), converged(_folder, "cheaper_occ", "psnr"),
         converged(_folder, "vanilla_occ", "ssim"), converged(_folder, "cheaper_occ", "ssim"),
         lambda f=_folder: report(f)["converge"]["paper"]["psnr_lost_db"],
         lambda f=_folder: 100 * report(f)["converge"]["paper"]["time_saved_99"]]))
_TWO = "lego-hierarchical-converge-3h"
QUOTED += [
    (r"\| \[lego_100, NeRF's two passes\]\(experiments/results/" + _TWO + r"/benchmark.md\) \| "
     r"(\d+) \| (\d+) / (\d+) \| ([\d.]+) / ([\d.]+) \| ([\d.]+) / ([\d.]+) \| (-?[\d.]+) dB "
     r"\| (\d+)% \|",
     [lambda: report(_TWO)["config"]["eval_times"][-1],
      lambda: report(_TWO)["converge"]["runs"]["h_vanilla_occ"]["steps"],
      lambda: report(_TWO)["converge"]["runs"]["h_cheaper_occ"]["steps"],
      converged(_TWO, "h_vanilla_occ", "psnr"), converged(_TWO, "h_cheaper_occ", "psnr"),
      converged(_TWO, "h_vanilla_occ", "ssim"), converged(_TWO, "h_cheaper_occ", "ssim"),
      lambda: report(_TWO)["converge"]["paper"]["psnr_lost_db"],
      lambda: 100 * report(_TWO)["converge"]["paper"]["time_saved_99"]]),
    (r"pooled on both passes ends\s+([\d.]+) dB below pool 1 \(([\d.]+) against ([\d.]+)\)\s+"
     r"for (\d+)% less\s+time",
     [lambda: report(_TWO)["converge"]["paper"]["psnr_lost_db"],
      converged(_TWO, "h_cheaper_occ", "psnr"), converged(_TWO, "h_vanilla_occ", "psnr"),
      lambda: 100 * report(_TWO)["converge"]["paper"]["time_saved_99"]]),
]


@pytest.mark.parametrize("pattern,values", QUOTED, ids=[q[0][:40] for q in QUOTED])
def test_each_quoted_figure_is_its_results_folder_rounded(pattern, values):
    m = re.search(pattern, README)
    assert m, f"the README no longer says {pattern!r}: update QUOTED with it"
    for printed, value in zip(m.groups(), values):
        assert same(printed, value()), f"README {printed}, the JSON {value()} ({pattern[:60]})"


def test_the_headline_table_is_its_benchmark_json():
    link = re.search(r"\[lego-budget-15m-hash\]\(experiments/results/(lego-budget-15m-hash)/",
                     README)
    assert link
    runs = report(link.group(1))["runs"]
    start = README.index("| method | steps in 900 s |")
    rows = [line for line in README[start:].split("\n\n")[0].splitlines()[2:]]
    assert len(rows) == len(runs)
    for line, r in zip(rows, runs):
        cells = [c.strip().strip("*") for c in line.strip("|").split("|")]
        at_300 = next(s for s in r["scored"] if s["at_seconds"] == 300.0)
        want = [r["steps"], r["seconds_per_step"], r["mlp_points_per_step"], at_300["psnr"],
                r["final_views"]["psnr"], r["final_views"]["ssim"],
                r["final_views"]["lpips_vgg"]]
        for printed, value in zip(cells[1:8], want):
            assert same(printed, value), f"{cells[0]}: README {printed}, the JSON {value}"
