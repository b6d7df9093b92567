"""``docs/results.md`` rendering: the models and sampler settings are spelled out, not dumped as dicts."""
from __future__ import annotations

from models.eval.report import write_report


def test_report_names_the_models_and_their_sampler_settings(tmp_path):
    out = tmp_path / "results.md"
    settings = {"runs": 2, "cases": 32, "coordinator_strength_full": 1.5,
                "models": {"full": {"weights": "motionrefit_addon/weights", "model_version": "step-7000", "step": 7000},
                           "no_mcm": {"weights": "models/eval/weights/no_mcm", "model_version": "step-6990",
                                      "step": 6990, "fixed_pairs_only": True}},
                "sampler": {"full": {"steps": 25, "guidance": 2.0, "coordinator_steps": 5, "coordinator_t_max": 20},
                            "no_mcm": {"steps": 25, "guidance": 2.0}}}
    write_report(out, {"final_loss": 0.1}, {"body_part": "| table |"}, {}, settings, {})
    text = out.read_text()
    assert "* full: `motionrefit_addon/weights` (model_version step-7000, training step 7000); " \
           "DDIM steps 25, guidance 2.0, coordinator_steps 5, coordinator_t_max 20" in text
    assert "* w/o MotionCutMix: `models/eval/weights/no_mcm` (model_version step-6990, training step 6990)" in text
    assert "* coordinator strength of the full row: 1.5" in text
    assert "None" not in text and "{" not in text
