"""What the workflows write: a run's identity, its output folder, and CSV tables.

A study or stability run writes ``<kind>.json`` (the identity: scene and plan values
and the code version, with a digest), one JSON file per finished part, and tables
as CSV. Resuming keeps the finished parts only when the identity is the same.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from pathlib import Path
from typing import Any

from .io import write_json
from .plan import Plan
from .scene import Scene

__all__ = ["csv_text", "prepare_output", "read_table", "run_identity"]


def run_identity(scene: Scene, plan: Plan, kind: str, version: str) -> dict[str, Any]:
    """What makes two runs the same (scene values, plan values, code version)."""
    ident = {"scene": scene.digest(extra=[kind]), "plan": plan.as_dict(), "version": version}
    text = json.dumps(ident, sort_keys=True, default=str)
    return {**ident, "digest": hashlib.sha256(text.encode()).hexdigest()[:16]}


def prepare_output(out: Path, folder: Path, ident: dict[str, Any], resume: bool,
                   what: str) -> None:
    """Write ``out/<what>.json``; keep ``folder``'s finished parts only when resuming the same run.

    Raises
    ------
    ValueError
        With ``resume``, when ``out`` holds another run (scene, plan or version differ).
    """
    marker = out / f"{what}.json"
    if resume and marker.exists():
        old = json.loads(marker.read_text())
        if old.get("digest") != ident["digest"]:
            raise ValueError(f"--resume: {out} holds another {what} run (scene or plan "
                             "differ); run without --resume or choose another --out")
    elif folder.exists():
        for f in folder.glob("*.json"):
            f.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    write_json(marker, ident)


def csv_text(rows: list[dict], columns: list[str]) -> str:
    """Rows as CSV text (floats by ``repr``, so they read back exactly; None as empty)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: ("" if r.get(c) is None else (repr(r[c]) if isinstance(r[c], float)
                                                     else r[c])) for c in columns})
    return buf.getvalue()


def read_table(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a CSV table the workflows write (numbers parsed; empty cells None)."""
    rows = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            row: dict[str, Any] = {}
            for k, x in r.items():
                if x == "":
                    row[k] = None
                elif x in ("True", "False"):
                    row[k] = x == "True"
                else:
                    try:
                        row[k] = int(x) if x.lstrip("-").isdigit() else float(x)
                    except ValueError:
                        row[k] = x
            rows.append(row)
    return rows
