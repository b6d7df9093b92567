"""Several ``python -m models.eval`` results side by side, as one markdown table: issue 11's done-when rows
(:func:`models.eval.done_when.done_when`, mean ± 95 % CI) and the body-part task's window-0 errors (the first
window, which only has the source's frames as context: where a context leak shows).

    python -m models.eval.compare docs/eval/ablation_v2_full.json docs/eval/ablation_v2_no_source_context.json \\
        --labels "v2" "no source context"

Rows that are not targets of issue 11 come last. Only results measured the same way (runs, cases, windows) are
comparable; the header says how each was measured."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from . import done_when as D

#: extra rows: (task, table, metric, format)
EXTRA = (("body_part", "sequence", "Err pose cm", ".1f"), ("body_part", "sequence", "Err root cm", ".1f"),
         ("body_part", "window0", "Err pose cm", ".1f"), ("body_part", "window0", "Err root cm", ".1f"),
         ("adjust", "sequence", "Moved root cm", ".1f"), ("style", "sequence", "FID", ".1f"),
         ("body_part", "sequence", "FID", ".1f"), ("adjust", "sequence", "FID", ".1f"))


def _full_metric(issue: dict, table: str, task: str, metric: str):
    rows = ((issue.get(table) or {}).get(task) or {}).get("rows") or []
    for r in rows:
        if r.get("method") == "full" and r.get("status") == "ok":
            return (r.get("metrics") or {}).get(metric)
    return None


def _cell(value, fmt: str) -> str:
    if value is None:
        return "–"
    if isinstance(value, dict):
        mean, ci = value.get("mean"), value.get("ci95")
        if mean is None:
            return "–"
        return f"{mean:{fmt}}" + (f" ± {ci:{fmt.lstrip('+')}}" if ci is not None else "")
    return f"{value:{fmt}}"


def compare(results: list[dict], labels: list[str]) -> str:
    """The markdown table for ``results`` (each a whole ``results.json`` dict), one column per label."""
    if len(results) != len(labels):
        raise ValueError(f"{len(results)} results but {len(labels)} labels")
    tables = [D.done_when(r.get("issue11") or {}) for r in results]
    head = ["| measure | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    how = []
    for r in results:
        s = r.get("settings") or {}
        how.append(f"{s.get('runs', '?')} × {s.get('cases', '?')}, {s.get('windows', '?')} windows")
    lines = head + ["| measured as (runs × cases) | " + " | ".join(how) + " |"]
    for i, row in enumerate(tables[0]):
        if row["value"] == "–" and all(t[i]["value"] == "–" for t in tables):
            continue
        lines.append(f"| {row['target']} | " + " | ".join(t[i]["value"] for t in tables) + " |")
    for task, table, metric, fmt in EXTRA:
        cells = [_cell(_full_metric(r.get("issue11") or {}, table, task, metric), fmt) for r in results]
        where = "window 0" if table == "window0" else "sequence"
        lines.append(f"| {D.TASK_TITLES[task]} {metric} ({where}) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.eval.compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("results", nargs="+", type=Path, help="results.json files of python -m models.eval")
    ap.add_argument("--labels", nargs="+", default=None, help="column titles (default: the file names)")
    args = ap.parse_args(argv)
    labels = args.labels or [p.stem for p in args.results]
    if len(labels) != len(args.results):
        ap.error(f"{len(args.results)} results but {len(labels)} labels")
    print(compare([json.loads(p.read_text()) for p in args.results], labels), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
