"""The docs describe the present: no page but the lab notebook is dated or speaks of
"today" (a measurement names its machine, not its day), and no code comment names a
CPU model or a date (the reason stays in the code, the figure in a doc beside its CPU)."""
import os
import re

from conftest import ROOT

DATED = re.compile(r"\b(Jan|Feb|Mar|Apr|May|Jun|Jul|Aug|Sep|Oct|Nov|Dec)[a-z]* 20\d\d\b"
                   r"|\b20\d\d-\d\d-\d\d\b|\btoday\b|\bthis session\b|\byesterday\b"
                   r"|\bthis morning\b|\blast session\b", re.IGNORECASE)
CPU_MODEL = re.compile(r"\bZen ?\d\b|\bXeon\b|\bEPYC\b|\bRyzen\b|\bCore i\d\b")
LOG = {os.path.join("docs", "lab-notebook.md")}


def files(folders, endings, skip=("results", "__pycache__", ".venv")):
    for folder in folders:
        for base, dirs, names in os.walk(os.path.join(ROOT, folder)):
            dirs[:] = [d for d in dirs if d not in skip]
            for name in names:
                if name.endswith(endings):
                    yield os.path.relpath(os.path.join(base, name), ROOT)


def hits(path, pattern):
    with open(os.path.join(ROOT, path), encoding="utf-8") as f:
        return [f"{path}:{i}: {line.strip()[:80]}" for i, line in enumerate(f, 1)
                if pattern.search(line)]


def test_no_page_but_the_log_is_dated_or_session_relative():
    pages = ["README.md", os.path.join("data", "README.md")]
    pages += [p for p in files(["docs"], (".md",)) if p not in LOG]
    found = [h for p in pages for h in hits(p, DATED)]
    assert not found, "dated or session-relative (move it to docs/lab-notebook.md):\n" + \
        "\n".join(found)


def test_no_code_names_a_cpu_model_or_a_date():
    code = list(files(["cheaper_nerf_tf", "experiments"], (".py", ".cc", ".h", ".flags")))
    code += ["Makefile"]
    found = [h for p in code for pattern in (CPU_MODEL, DATED) for h in hits(p, pattern)]
    assert not found, "a CPU model or a date in code (say it in docs/ beside its CPU):\n" + \
        "\n".join(found)
