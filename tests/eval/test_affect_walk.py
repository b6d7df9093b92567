"""Affect = Auto on the shipped weights: "wave with the right hand" on a captured walk of the test split (the
eval's captured walks: normal style, Bandai ``walk``), nothing else set. The part head frees the right arm only,
so the legs and the root stay on the source and the wrist waves. Also Auto's agreement with the test triplets'
changed parts, which :func:`models.eval.part_head.evaluate_affect` measures."""
from __future__ import annotations

import numpy as np
import pytest

from models.eval import measures as X


def _first_test_walk(bandai_dir):
    """The first (by id) captured normal straight walk of the test split that is at least 3 s long (the
    prepared corpus leaves out the 1 s dataset-1 take too)."""
    from models.data.labels import parse_stem
    from models.data.splits import split_ids
    from models.eval.walks import WALK_STYLE
    from motionrefit_addon.io.bandai import load_bandai_clip

    for cid in sorted(i for i in split_ids("test")
                      if parse_stem(i).content == "walk" and parse_stem(i).style == WALK_STYLE):
        clip = load_bandai_clip(bandai_dir / cid.split("_")[0] / "data" / f"{cid}.bvh")
        if clip.duration >= 3.0:
            return cid, clip
    raise AssertionError("the test split has no captured normal walk of 3 s or more")


def test_wave_on_a_captured_walk_with_affect_auto_keeps_legs_and_root(bandai_dir):
    from motionrefit_addon.core.engine import get_editor
    from motionrefit_addon.core.fk import keypoints

    cid, clip = _first_test_walk(bandai_dir)
    editor = get_editor()                                 # the shipped weights, with their part head
    assert editor.part_head is not None
    out = editor.edit(clip, "wave with the right hand", editor.settings())
    assert out.meta["settings"]["affect"] == "auto"
    assert out.meta["affect"]["source"] == "part_head+word_rule" and out.meta["affect_parts"] == "right_arm"
    src, edited = keypoints(clip), keypoints(out)
    dist = lambda idx: 100.0 * np.linalg.norm(edited[:, idx] - src[:, idx], axis=-1)   # noqa: E731  cm, world
    legs = float(np.median(dist(list(X.LEG_KEYPOINTS))))
    root = float(np.median(dist([0])))
    wrist = float(np.median(dist([X.WRIST["right"]])))
    assert legs <= 2.0, f"legs moved {legs:.2f} cm (median) on {cid}"
    assert root <= 2.0, f"root moved {root:.2f} cm (median) on {cid}"
    assert wrist >= 10.0, f"the right wrist moved only {wrist:.2f} cm (median) on {cid}"
    # and the model alone (nothing locked) moves the legs: the lock is what keeps them
    alone = keypoints(editor.edit(clip, "wave with the right hand", editor.settings(affect="whole_body")))
    assert float(np.median(100.0 * np.linalg.norm(alone[:, list(X.LEG_KEYPOINTS)] - src[:, list(X.LEG_KEYPOINTS)],
                                                  axis=-1))) > legs


def test_affect_agreement_counts_sets_per_kind():
    from models.eval.part_head import affect_agreement
    from motionrefit_addon.core.affect import PARTS

    labels = np.array([[0, 1, 0, 0, 0], [0, 1, 0, 1, 0], [1, 1, 1, 1, 1], [0, 0, 1, 0, 0]], np.float32)
    free = [("right_arm",), ("right_arm",), PARTS, ("legs", "root")]
    out = affect_agreement(free, labels, ["body_part", "body_part", "style", "adjust"])
    assert out["body_part"] == {"cases": 2, "exact": 50.0, "no wrong lock": 50.0, "locks nothing": 0.0}
    assert out["style"]["locks nothing"] == 100.0 and out["adjust"]["exact"] == 100.0   # legs bring the root


@pytest.mark.slow
def test_evaluate_affect_on_the_test_split_runs_both_rules(small_corpus):
    from models.eval.part_head import evaluate_affect
    from motionrefit_addon.core.weights import DEFAULT_FOLDER

    def embed(texts):
        from motionrefit_addon.core.text import TextEncoder
        from motionrefit_addon.core.weights import load_manifest
        return TextEncoder.from_manifest(load_manifest(DEFAULT_FOLDER)).embed(list(texts))

    out = evaluate_affect(DEFAULT_FOLDER, embed, 48, split="test", corpus=small_corpus)
    assert out["part_head"] is not None and out["word_rule"] is not None and out["auto"] is not None
    for rule in ("part_head", "word_rule", "auto"):
        assert sum(v["cases"] for v in out[rule].values()) == 48
        assert all(0.0 <= v["exact"] <= v["no wrong lock"] <= 100.0 for v in out[rule].values())
