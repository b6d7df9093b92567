"""masks.json and instructions.json: valid names, coverage of the real labels, disjoint phrasings,
and the motion-energy check on real clips."""
from __future__ import annotations

import numpy as np
import pytest

from models.data.instructions import Instructions, template_fields
from models.data.masks import MaskTable, check_clip
from motionrefit_addon.core.resample import resample_clip


def _labels(bandai_dir, kind):
    out = set()
    for ds in ("dataset-1", "dataset-2"):
        lines = (bandai_dir / ds / "cfg" / f"{kind}_label.txt").read_text().split()
        out |= {line.split("_", 1)[1] for line in lines}
    return out


def test_every_real_content_and_style_has_phrasings(bandai_dir):
    data = Instructions("train").data
    assert _labels(bandai_dir, "content") <= set(data["contents"])
    assert _labels(bandai_dir, "style") - {"normal"} <= set(data["styles"])
    masks = MaskTable.load()
    assert set(masks.contents) <= _labels(bandai_dir, "content")
    assert {"walk", "run", "wave-right-hand", "raise-up-both-hands", "kick", "bow"} <= set(masks.contents)


def test_train_and_heldout_phrasings_are_disjoint():
    train, held = Instructions("train").all_phrases(), Instructions("val").all_phrases()
    assert train and held and not (train & held)
    assert Instructions("test").all_phrases() == held


def test_templates_only_use_known_placeholders():
    data = Instructions("train").data
    known = {"imperative", "third", "gerund", "source_gerund", "part", "adjective", "manner", "half", "side",
             "amount", "more", "instruction", "when", "When"}
    for group in (data["templates"], data["adjust"]):
        for entry in group.values():
            for t in entry["train"] + entry["heldout"]:
                assert template_fields(t) <= known, t


def test_unknown_split_is_refused():
    with pytest.raises(ValueError, match="unknown split"):
        Instructions("training")


def test_mask_parts_match_the_labels():
    m = MaskTable.load()
    assert m.contents["wave-right-hand"].hard_names == ["right_shoulder", "right_elbow", "right_wrist"]
    assert set(m.contents["raise-up-both-hands"].hard_names) >= {"left_elbow", "right_elbow"}
    assert "pelvis" in m.contents["walk"].hard_names
    for mask in list(m.contents.values()) + list(m.parts.values()):
        assert not np.any(mask.hard & mask.soft) and not mask.soft[0]


def test_energy_check_accepts_the_right_arm_and_flags_the_wrong_one(clip_by_id):
    clip = resample_clip(clip_by_id["dataset-2_wave-right-hand_normal_001"], 10.0)
    m = MaskTable.load()
    ok = check_clip("wave", "wave-right-hand", m.parts["right_arm"], clip.rotations, 10.0)
    bad = check_clip("wave", "wave-right-hand", m.parts["left_arm"], clip.rotations, 10.0)
    assert not ok.flagged, ok.reason
    assert bad.flagged and "outside" in bad.reason


# -- the phrasing bank (issue 11: a larger training bank, held-out sets frozen) ---------------------------------
def _phrase_lists(data=None):
    """``{"contents/walk/imperative": {"train": [...], "heldout": [...]}, ...}`` for every phrase list."""
    out = {}

    def walk(node, path):
        if isinstance(node, dict):
            if "train" in node and "heldout" in node:
                out["/".join(path)] = node
            else:
                for k, v in node.items():
                    walk(v, path + (k,))
    walk({k: v for k, v in (data or Instructions("train").data).items() if k != "about"}, ())
    return out


#: sha256 of the held-out lists (json, sorted keys) as validation, test and models.eval have always used them;
#: a change here makes every held-out number incomparable with earlier results (docs/results.md)
HELDOUT_SHA256 = "0037f997504bb10c26ee56349e79250918a8de370b890183f59b71cd7899b6ab"


def test_heldout_phrasings_are_the_frozen_evaluation_set():
    import hashlib
    import json
    held = {path: entry["heldout"] for path, entry in _phrase_lists().items()}
    assert len(held) == 155
    digest = hashlib.sha256(json.dumps(held, sort_keys=True).encode()).hexdigest()
    assert digest == HELDOUT_SHA256, "a held-out list changed: add phrasings to 'train' only"


def test_sided_phrasings_name_only_their_own_side():
    """A phrasing under a left key never says "right" (and vice versa), an unsided one neither: mirroring
    (``swap_sides``) swaps these words, so "left" as in "nothing left" or "right" as in "right away" would
    turn into a wrong side."""
    import re
    word = re.compile(r"(?<![A-Za-z])(left|right)(?:wards)?(?![A-Za-z])", re.IGNORECASE)
    for path, entry in _phrase_lists().items():
        own = {s for s in ("left", "right") if s in path}
        for phrase in entry["train"] + entry["heldout"]:
            said = {m.lower() for m in word.findall(phrase)}
            assert said <= own, f"{path}: {phrase!r} says {sorted(said - own)}"
    # and every sided content / part phrasing says its side (else mirroring could not flip it)
    data = Instructions("train").data
    for key in ("wave-left-hand", "raise-up-right-hand", "walk-turn-left", "walk-right"):
        side = "left" if "left" in key else "right"
        for form, entry in data["contents"][key].items():
            for phrase in entry["train"]:
                assert side in word.findall(phrase.lower()), (key, form, phrase)


def test_training_bank_is_large():
    data = Instructions("train").data
    for content, forms in data["contents"].items():
        for form, entry in forms.items():
            assert len(entry["train"]) >= 8, (content, form)
    for style, forms in data["styles"].items():
        for form, entry in forms.items():
            assert len(entry["train"]) >= 8, (style, form)
    sizes = {kind: len(entry["train"]) for kind, entry in data["templates"].items()}
    assert sizes["body_part"] >= 20 and sizes["style"] >= 20 and sizes["body_part_with_part"] >= 15, sizes
    assert sum("{source_gerund}" in t for t in data["templates"]["body_part"]["train"]) >= 8
    for name, entry in list(data["adjust"].items()) + list(data["parts"].items()):
        assert len(entry["train"]) >= 6, name


def test_placeholders_fit_each_list():
    """Each template list uses only the fields its renderer fills (``Instructions.body_part`` etc.), the
    fields a kind needs are there, and content phrases and fillers have none."""
    from models.data.adjust import ADJUSTMENTS
    data = Instructions("train").data
    content = {"imperative", "third", "gerund"}
    allowed = {"body_part": content | {"source_gerund"}, "body_part_with_part": content | {"source_gerund", "part"},
               "style": content | {"adjective", "manner"}, "style_half": content | {"adjective", "manner", "half"},
               "temporal": {"instruction", "when", "When"}}
    needed = {"body_part_with_part": {"part"}, "style_half": {"half"}, "temporal": {"instruction"}}
    for kind, entry in data["templates"].items():
        for t in entry["train"] + entry["heldout"]:
            fields = template_fields(t)
            assert fields <= allowed[kind] and needed.get(kind, set()) <= fields, (kind, t)
            assert kind != "temporal" or fields & {"when", "When"}, t
            assert kind not in ("style", "style_half") or fields & {"adjective", "manner"}, t
            assert kind not in ("body_part", "body_part_with_part") or fields & content, t
    for name, entry in data["adjust"].items():
        for t in entry["train"] + entry["heldout"]:
            fields = template_fields(t)
            assert fields <= {"side", "amount", "more", "imperative"}, (name, t)
            assert ("side" in fields) == ADJUSTMENTS[name].sided, (name, t)
    for path, entry in _phrase_lists().items():
        if not path.startswith(("templates/", "adjust/")):
            for phrase in entry["train"] + entry["heldout"]:
                assert "{" not in phrase and "}" not in phrase, (path, phrase)


def test_no_heldout_phrase_is_reused_inside_a_training_phrase():
    """Held-out contents and fillers stay new wording: none appears (as whole words) in a training phrasing of
    any list, e.g. no train "stroll ahead slowly" beside the held-out "stroll ahead"."""
    import re
    lists = _phrase_lists()
    train = [p for entry in lists.values() for p in entry["train"]]
    for path, entry in lists.items():
        if path.startswith(("templates/", "adjust/")):
            continue
        for held in entry["heldout"]:
            pattern = re.compile(r"(?<![\w-])" + re.escape(held) + r"(?![\w-])", re.IGNORECASE)
            assert not [p for p in train if pattern.search(p)], (path, held)
