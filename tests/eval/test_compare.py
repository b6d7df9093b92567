"""models.eval.compare: results side by side, each column from its own file."""
from __future__ import annotations

import json

import pytest

from models.eval.compare import compare, main


def _results(r1: list[float], w0_pose: float, runs: int) -> dict:
    per_run = {"full": [{"E2T R@1": v} for v in r1], "mdm_bp": [{"E2T R@1": v - 6.0} for v in r1]}
    row = {"method": "full", "status": "ok", "metrics": {"Err pose cm": {"mean": w0_pose, "ci95": 0.25}}}
    return {"settings": {"runs": runs, "cases": 64, "windows": 3},
            "issue11": {"sequence": {"body_part": {"per_run": per_run, "rows": []}},
                        "window0": {"body_part": {"rows": [row]}}}}


def test_each_column_holds_its_own_file_s_numbers():
    a, b = _results([40.0, 42.0], 9.0, 2), _results([50.0, 50.0, 50.0, 50.0], 7.5, 4)
    table = compare([a, b], ["A", "B"])
    lines = table.splitlines()
    assert lines[0] == "| measure | A | B |"
    assert "| measured as (runs × cases) | 2 × 64, 3 windows | 4 × 64, 3 windows |" in lines
    r1 = next(line for line in lines if line.startswith("| body part E2T R@1 ≥ 45 |")).split("|")
    assert r1[2].strip().startswith("41.0 ± ") and r1[3].strip() == "50.0 ± 0.0"
    diff = next(line for line in lines if line.startswith("| body part R@1 ≥ inpainting")).split("|")
    assert diff[2].strip().startswith("+6.0") and diff[3].strip().startswith("+6.0")
    assert "| body part Err pose cm (window 0) | 9.0 ± 0.2 | 7.5 ± 0.2 |" in lines
    style = next(line for line in lines if line.startswith("| style E2T R@1 ≥ 65 |"))
    assert style == "| style E2T R@1 ≥ 65 | not measured | not measured |"


def test_the_command_reads_files_and_checks_the_labels(tmp_path, capsys):
    paths = []
    for name, res in (("x", _results([30.0, 31.0], 8.0, 2)), ("y", _results([35.0, 36.0], 8.5, 2))):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(res))
    assert main([str(p) for p in paths]) == 0
    out = capsys.readouterr().out
    assert out.startswith("| measure | x | y |") and "| body part Err pose cm (window 0) | 8.0 ± 0.2 | 8.5 ± 0.2 |" in out
    with pytest.raises(SystemExit):
        main([str(paths[0]), "--labels", "one", "two"])
