"""The panel's example instructions (``motionrefit_addon/instruction_examples.json``) are what
``models.data.examples`` makes from the training phrasing bank today, in train phrasings only."""
from __future__ import annotations

import json
import re

from models.data.examples import EXAMPLES_PATH, GROUPS, build_examples, examples_text
from models.data.instructions import ANNOTATIONS, Instructions


def test_the_shipped_file_matches_the_phrasing_bank():
    assert EXAMPLES_PATH.read_text(encoding="utf-8") == examples_text(), (
        "motionrefit_addon/instruction_examples.json is out of date with models/data/annotations/instructions.json: "
        "run `.venv/bin/python -m models.data examples` and commit the file")


def test_examples_use_no_held_out_phrasing():
    train = Instructions("train").all_phrases()
    held = {p for p in Instructions("test").all_phrases() if p.strip() and p not in train}
    examples = [e for g in build_examples()["groups"] for e in g["examples"]]
    # the template placeholders ("{imperative}") are not words of a sentence; the fillers are
    words = {p for p in held if "{" not in p}
    leaks = [(e, p) for e in examples for p in words if re.search(rf"(?<![\w-]){re.escape(p)}(?![\w-])", e)]
    assert leaks == []
    assert len(examples) == len(set(examples)) >= 40


def test_groups_and_kinds():
    data = build_examples()
    assert [(g["kind"], g["label"]) for g in data["groups"]] == list(GROUPS)
    body, style, adjust = (g["examples"] for g in data["groups"])
    assert "wave your right hand" in body and "kick" in body and "walk" not in body   # locomotion is not a body part
    assert "walk like an old man" in style and "walk happily" in style
    assert "raise the left arm higher" in adjust and "walk faster" in adjust
    assert all(e == " ".join(e.split()) and "{" not in e for g in data["groups"] for e in g["examples"])


def test_a_changed_bank_changes_the_examples(tmp_path):
    """The generator reads the bank, not a list of its own: a new first train phrasing shows up."""
    bank = json.loads((ANNOTATIONS / "instructions.json").read_text())
    bank["styles"]["old"]["manner"]["train"].insert(0, "like a very old sailor")
    path = tmp_path / "instructions.json"
    path.write_text(json.dumps(bank))
    style = build_examples(path)["groups"][1]["examples"]
    assert "walk like a very old sailor" in style and "walk like a very old sailor" not in examples_text()
