"""The README's figures against the results JSON they quote, rounded as printed, so that
the two cannot drift apart: the headline table and the paper's-trade table row by row
(each row's link names its folder), and the figures quoted in its prose."""
import json
import os
import re

import pytest

from conftest import ROOT

RESULTS = os.path.join(ROOT, "experiments", "results")
with open(os.path.join(ROOT, "README.md")) as _f:
    README = _f.read()
RESULTS_SECTION = README[README.index("## Results\n"):README.index("## Quick start\n")]
# the run of each headline folder that its row quotes (lego-budget-15m-hash's cheaper_hash
# then sampled 64 points a ray; its hash_march is the marcher, today's cheaper_hash)
# (None: a make train run's folder, experiments/run_result.py's result.json)
HEADLINE_RUN = {"lego-budget-15m-hash": "hash_march", "lego200-budget-15m": "cheaper_hash",
                "fern-budget-15m": "cheaper_hash", "fern-15m-v2-avx2": None,
                "fruit-15m-v4-eval": None}


def report(folder: str) -> dict:
    with open(os.path.join(RESULTS, folder, "benchmark.json")) as f:
        return json.load(f)


def result(folder: str) -> dict:
    with open(os.path.join(RESULTS, folder, "result.json")) as f:
        return json.load(f)


def run(folder: str, method: str) -> dict:
    return next(r for r in report(folder)["runs"] if r["method"] == method)


def same(printed: str, value: float) -> bool:
    """value rounded to printed's decimals reads as printed."""
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return f"{value:.{decimals}f}" == printed


def table(header: str):
    """The rows of the README table whose header starts with `header`: (folder of the
    row's link, its cells)."""
    start = RESULTS_SECTION.index(header)
    lines = RESULTS_SECTION[start:].split("\n\n")[0].splitlines()[2:]
    out = []
    for line in lines:
        folder = re.search(r"\(experiments/results/([\w.-]+)/(?:benchmark|result)\.md\)",
                           line)
        assert folder, f"a row without its results folder: {line}"
        out.append((folder.group(1), [c.strip() for c in line.strip("|").split("|")]))
    return out


def test_the_headline_table_is_its_results_json():
    rows = table("| scene, pixels (views) |")
    assert [f for f, _ in rows] == list(HEADLINE_RUN)
    for folder, cells in rows:
        if HEADLINE_RUN[folder] is None:  # a make train run: no vanilla beside it
            r = result(folder)
            assert int(re.search(r"\((\d+)\)\]", cells[0]).group(1)) == r["views"]
            assert cells[2].startswith(f"{r['train_seconds'] / 60:.0f} min")
            for printed, key in zip(cells[3:6], ("psnr", "ssim", "lpips_vgg")):
                assert same(printed, r[key]), f"{folder}: README {printed}, the JSON {r[key]}"
            assert cells[6] == "-"
            continue
        r, vanilla = run(folder, HEADLINE_RUN[folder]), run(folder, "vanilla")
        views = int(re.search(r"\((\d+)\)\]", cells[0]).group(1))
        assert views == r["final_views"]["num_images"]
        assert cells[2].startswith(f"{report(folder)['budget_seconds'] / 60:.0f} min")
        want = [r["final_views"][k] for k in ("psnr", "ssim", "lpips_vgg")]
        want.append(vanilla["final_views"]["psnr"])
        for printed, value in zip(cells[3:7], want):
            assert same(printed, value), f"{folder}: README {printed}, the JSON {value}"


def test_the_papers_trade_table_is_its_converge_json():
    rows = table("| scene | PSNR, pool 1 / 4 |")
    assert len(rows) == 3
    for folder, cells in rows:
        c = report(folder)["converge"]
        pool1, pool4 = (next(v for k, v in c["runs"].items() if k.endswith(name))
                        for name in ("vanilla_occ", "cheaper_occ"))
        printed = re.findall(r"[\d.]+", cells[1] + " " + cells[2] + " " + cells[3])
        want = [pool1["final"]["psnr"], pool4["final"]["psnr"], c["paper"]["psnr_lost_db"],
                100 * c["paper"]["time_saved_99"]]
        assert len(printed) == 4
        for p, value in zip(printed, want):
            assert same(p, value), f"{folder}: README {p}, the JSON {value}"


# (regex on the README's Results with one group per figure, [the figure's value])
QUOTED = [
    (r"short of NeRF by ([\d.]+) dB in 15 minutes",
     [lambda: 26.17 - result("fern-15m-v2-avx2")["psnr"]]),
]


@pytest.mark.parametrize("pattern,values", QUOTED, ids=[q[0][:40] for q in QUOTED])
def test_each_quoted_figure_is_its_results_folder_rounded(pattern, values):
    m = re.search(pattern, RESULTS_SECTION)
    assert m, f"the README no longer says {pattern!r}: update QUOTED with it"
    for printed, value in zip(m.groups(), values):
        assert same(printed, value()), f"README {printed}, the JSON {value()} ({pattern[:60]})"
