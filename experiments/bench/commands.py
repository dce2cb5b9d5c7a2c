"""The command line a result records, free of the machine that ran it.

An absolute path in a flag's value is written relative to the checkout (`../shared/...`
for the data beside it, `runs/...` inside it), and one under the temporary folder as
$TMPDIR/..., so that a committed command reads the same on every machine and runs from
any checkout's root.
"""

from __future__ import annotations

import os
import re
import shlex
import tempfile
from typing import Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_ABSOLUTE = re.compile(r"^(--?[\w-]+=)(\S*/\S*)$")
_PLAIN = re.compile(r"^[\w@%+=:,./$-]+$")  # needs no quotes


def portable_path(path: str, root: str = ROOT) -> str:
    """path relative to root where it lies on root's file system tree, else as given;
    under the temporary folder, $TMPDIR/<rest>."""
    real = os.path.normpath(path)
    tmp = os.path.normpath(tempfile.gettempdir())
    if real == tmp or real.startswith(tmp + os.sep):
        return "$TMPDIR" + real[len(tmp):]
    parent = os.path.dirname(os.path.normpath(root))
    if real.startswith(parent + os.sep):
        return os.path.relpath(real, root)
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


def write_result(out_dir: str, stem: str, report: dict, lines: Sequence[str]) -> None:
    """A result folder's <stem>.json (report, with its command) and <stem>.md (lines),
    and the table on stdout."""
    import json

    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, f"{stem}.json"), "w") as f:
        json.dump(report, f, indent=2)
    with open(os.path.join(out_dir, f"{stem}.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
