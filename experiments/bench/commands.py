"""The command line a result records, free of the machine that ran it.

An absolute path in a flag's value is written relative to the checkout (`../shared/...`
for the data beside it, `runs/...` inside it), and one elsewhere under the temporary
folder as $TMPDIR/..., so that a committed command reads the same on every machine and runs from
any checkout's root.
"""

from __future__ import annotations

import os
import re
import shlex
import tempfile
from typing import Any, Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_ABSOLUTE = re.compile(r"^(--?[\w-]+=)(.*/.*)$")  # a path may hold spaces
_PLAIN = re.compile(r"^[\w@%+=:,./$-]+$")  # needs no quotes


def portable_path(path: str, root: str = ROOT) -> str:
    """path relative to root where it lies under root's parent (the checkout and what is
    beside it, such as ../shared), else $TMPDIR/<rest> under the temporary folder, else
    as given. The checkout comes first: a clone inside the temporary folder records
    runs/x, not $TMPDIR/<the clone>/runs/x."""
    real = os.path.normpath(path)
    parent = os.path.dirname(os.path.normpath(root))
    if real.startswith(parent.rstrip(os.sep) + os.sep):
        return os.path.relpath(real, root)
    tmp = os.path.normpath(tempfile.gettempdir())
    if real == tmp or real.startswith(tmp + os.sep):
        return "$TMPDIR" + real[len(tmp):]
    return path


def portable_arg(arg: str, root: str = ROOT) -> str:
    """--flag=/an/absolute/path (or a comma-separated list of paths) with each path made
    portable; other arguments unchanged."""
    m = _ABSOLUTE.match(arg)
    if not m:
        return arg
    return m.group(1) + ",".join(portable_path(p, root) if p.startswith("/") else p
                                 for p in m.group(2).split(","))


def command(program: str, argv: Sequence[str]) -> str:
    """'python -m <program> <args>', each argument portable and shell-quoted where it
    needs it ($TMPDIR left for the shell to expand)."""
    args = (portable_arg(a) for a in argv)
    return " ".join(["python -m", program,
                     *(a if _PLAIN.match(a) else shlex.quote(a) for a in args)])


def portable_values(value: Any, root: str = ROOT) -> Any:
    """value (a report: dicts, lists, strings, numbers) with every string that is an
    absolute path, or a comma-separated list of them, made portable (portable_path)."""
    if isinstance(value, dict):
        return {k: portable_values(v, root) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [portable_values(v, root) for v in value]
    if isinstance(value, str) and value.startswith("/"):
        return ",".join(portable_path(p, root) if p.startswith("/") else p
                        for p in value.split(","))
    return value


def write_json(path: str, report: dict) -> None:
    """report as JSON at path, its paths portable (portable_values): what every results
    file is written with, so that none names a folder of the machine that made it."""
    import json

    with open(path, "w") as f:
        json.dump(portable_values(report), f, indent=2)


def write_result(out_dir: str, stem: str, report: dict, lines: Sequence[str]) -> None:
    """A result folder's <stem>.json (report, with its command) and <stem>.md (lines),
    and the table on stdout."""
    os.makedirs(out_dir, exist_ok=True)
    write_json(os.path.join(out_dir, f"{stem}.json"), report)
    with open(os.path.join(out_dir, f"{stem}.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
