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
