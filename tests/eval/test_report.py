"""``docs/results.md`` rendering: the models and sampler settings are spelled out, not dumped as dicts."""
from __future__ import annotations

import json

import pytest

from models.eval.results_doc import rerender, write_results

SETTINGS = {"runs": 2, "cases": 32, "windows": 3, "frames": 44, "coordinator_strength_full": 1.5,
            "command": "python -m models.eval --quick",
            "models": {"full": {"weights": "motionrefit_addon/weights", "model_version": "step-7000", "step": 7000},
                       "no_mcm": {"weights": "models/eval/weights/no_mcm", "model_version": "step-6990",
                                  "step": 6990, "fixed_pairs_only": True}},
            "sampler": {"full": {"steps": 25, "guidance": 2.0, "coordinator_steps": 5, "coordinator_t_max": 20},
                        "no_mcm": {"steps": 25, "guidance": 2.0}}}


def test_report_names_the_models_and_their_sampler_settings(tmp_path):
    out = tmp_path / "results.md"
    write_results(out, {"settings": SETTINGS, "evaluator": {"final_loss": 0.1}})
    text = out.read_text()
    assert "Full model evaluated: **step-7000** (`motionrefit_addon/weights`)" in text
    assert "* full: `motionrefit_addon/weights` (model_version step-7000, training step 7000); " \
           "steps 25, guidance 2.0, coordinator_steps 5, coordinator_t_max 20" in text
    assert "* w/o MotionCutMix: `models/eval/weights/no_mcm` (model_version step-6990, training step 6990)" in text
    assert "* coordinator strength of the full row: 1.5" in text
    assert "python -m models.eval --quick" in text
    assert "None" not in text and "{" not in text


def test_rerender_rebuilds_the_page_from_its_json_and_adds_the_speed_section(tmp_path):
    js, md = tmp_path / "results.json", tmp_path / "results.md"
    js.write_text(json.dumps({"settings": SETTINGS, "evaluator": {"final_loss": 0.1}}))
    write_results(md, json.loads(js.read_text()))
    before = md.read_text()
    speed = {"clip": "10 s demo walk", "instruction": "raise the left arm higher", "addon_model_version": "step-7000",
             "checkpoint": "checkpoints/v2/last.pt", "torch": "2.5", "threads": 1, "addon_sampler_s": 0.5,
             "addon_e2e_s": 0.6, "addon_steps": 25, "addon_denoiser_calls": 500, "addon_coordinator_calls": 0,
             "reference_sampler_s": 20.0, "reference_denoiser_calls": 4000, "reference_coordinator_calls": 0,
             "speedup_sampler": 40.0}
    rerender(js, md, speed)
    assert json.loads(js.read_text())["speed"] == speed
    after = md.read_text()
    head = before.split("## Paper reference")[0]
    assert "## Speed" not in before and after.startswith(head)
    assert after[len(head):].startswith("## Speed (issue 7)")
    assert "Measured sampler speed-up: **40.0x**" in after


def test_report_lists_rows_added_later_with_their_command(tmp_path):
    out = tmp_path / "results.md"
    settings = dict(SETTINGS, added_rows=[{"rows": ["auto"], "tasks": ["adjust", "style"],
                                           "command": "python -m models.eval --add-rows --rows auto"}])
    write_results(out, {"settings": settings, "evaluator": {"final_loss": 0.1}})
    text = out.read_text()
    assert ("Rows auto of adjust, style added later, on the same weights and cases: "
            "`python -m models.eval --add-rows --rows auto`.") in text
    write_results(out, {"settings": SETTINGS, "evaluator": {"final_loss": 0.1}})
    assert "added later" not in out.read_text()


def test_report_names_only_the_command_that_made_each_added_row(tmp_path):
    """A later --add-rows run that replaces rows takes their line: each row shown is named with its own command."""
    out = tmp_path / "results.md"
    runs = [{"rows": ["auto"], "tasks": ["body_part", "style", "adjust"], "command": "first"},
            {"rows": ["auto"], "tasks": ["body_part", "style"], "command": "second"},
            {"rows": ["auto", "no_mcm"], "tasks": ["body_part", "adjust"], "command": "third"}]
    write_results(out, {"settings": dict(SETTINGS, added_rows=runs), "evaluator": {"final_loss": 0.1}})
    lines = [line for line in out.read_text().splitlines() if "added later" in line]
    assert lines == ["Rows auto of style added later, on the same weights and cases: `second`.",
                     "Rows auto, no_mcm of body_part, adjust added later, on the same weights and cases: `third`."]


def test_a_validation_run_says_so_and_a_test_run_stays_as_it_was(tmp_path):
    """``--split val`` results are for choosing a setting: their page names the validation split in the title, a
    banner and the case counts; results without a split (every run before ``--split``) read as the test split's."""
    out = tmp_path / "results.md"
    write_results(out, {"settings": SETTINGS, "evaluator": {"final_loss": 0.1}, "issue11": {"split": "val"}})
    text = out.read_text()
    assert text.startswith("# Results: `python -m models.eval` on the Bandai Namco validation split")
    assert "**Validation split**: for choosing a setting, not the reported results" in text
    assert "2 runs, 32 validation cases per task" in text and "test cases" not in text
    write_results(out, {"settings": SETTINGS, "evaluator": {"final_loss": 0.1}, "issue11": {}})
    text = out.read_text()
    assert text.startswith("# Results: `python -m models.eval` on the Bandai Namco test split")
    assert "2 runs, 32 test cases per task" in text and "Validation split" not in text


def test_reruns_into_a_results_file_draw_on_its_own_split(tmp_path):
    """``--add-rows`` and ``--sides-only`` draw their cases on the split the results were made on; a validation run
    needs its own ``--out``."""
    from models.eval.__main__ import RESULTS_MD, _split_of, check_split_out, main

    assert _split_of({"issue11": {"split": "val"}}) == "val"
    assert _split_of({"issue11": {}}) == "test" and _split_of({}) == "test"
    with pytest.raises(SystemExit) as e:
        main(["--split", "train"])
    assert e.value.code == 2          # argparse: only test and val are evaluation splits
    with pytest.raises(ValueError, match="pass another --out"):
        check_split_out("val", RESULTS_MD)       # validation results never go into docs/results.md
    check_split_out("test", RESULTS_MD)
    check_split_out("val", tmp_path / "results.md")
