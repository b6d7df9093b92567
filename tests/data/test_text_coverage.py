"""models.data.text_coverage: labels read from the samplers' details, nearest-training-instruction agreement,
and a run on real clips with the shipped text encoder."""
from __future__ import annotations

import numpy as np
import pytest

from models.data.text_coverage import KINDS, coverage_table, labels_of, nearest_coverage, text_coverage


def test_labels_of_sampler_details():
    assert labels_of("body_part:wave-left-hand:left_arm") == {
        "kind": "body_part", "content": "wave-left-hand", "part": "left_arm", "side": "left", "amount": "-"}
    assert labels_of("temporal:end:K3:k1|body_part:guide:right_arm|source_context")["side"] == "right"
    assert labels_of("body_part:walk-turn-right:lower_body|mirrored")["side"] == "right"
    assert labels_of("body_part:raise-up-both-hands:both_arms")["side"] == "both"
    assert labels_of("body_part:bow:upper_body")["side"] == "-"
    assert labels_of("style:old:upper") == {"kind": "style", "content": "elderly", "part": "upper", "side": "-",
                                            "amount": "-"}
    assert labels_of("style:masculinity:whole")["content"] == labels_of("style:masculine:lower")["content"]
    a = labels_of("temporal:start:K2:k0|adjust:raise_arm:left:large|mirrored")
    assert (a["content"], a["side"], a["amount"]) == ("raise_arm", "left", "large")
    assert labels_of("adjust:lean_back:-:small")["side"] == "-"
    assert labels_of("pair:wave-left-hand->wave-right-hand:normal")["content"] == "wave-right-hand"
    with pytest.raises(ValueError, match="cannot read"):
        labels_of("style:old")


#: the words of the sentences below: a fixed vocabulary, so separate calls embed into the same columns
VOCAB = ("wave", "your", "the", "left", "right", "hand", "please", "walk", "forward", "slowly", "dance")


def test_mirror_closure_adds_each_sided_instruction_on_the_other_side():
    from models.data.text_coverage import mirror_closure
    texts = ["wave your left hand", "bow", "lean back a little"]
    details = ["body_part:wave-left-hand:left_arm", "body_part:bow:upper_body", "adjust:lean_back:-:small"]
    out_t, out_l = mirror_closure(texts, [labels_of(d) for d in details], details)
    assert out_t == texts + ["wave your right hand"]
    assert (out_l[-1]["content"], out_l[-1]["part"], out_l[-1]["side"]) == ("wave-right-hand", "right_arm", "right")


def _bag_of_words(texts):
    """A plain bag-of-words embedding (a real, transparent similarity for checking the counting)."""
    out = np.zeros((len(texts), len(VOCAB)))
    for i, t in enumerate(texts):
        for w in t.split():
            out[i, VOCAB.index(w)] += 1
    return out


def _lab(content, part="-", side="-", amount="-"):
    return {"kind": "body_part", "content": content, "part": part, "side": side, "amount": amount}


def test_nearest_coverage_counts_right_and_wrong_neighbours():
    train = ["wave your left hand", "wave your right hand", "walk forward"]
    train_labels = [_lab("wave-left-hand", "left_arm", "left"), _lab("wave-right-hand", "right_arm", "right"),
                    _lab("walk", "lower_body")]
    held = ["wave the left hand please", "walk forward slowly", "wave your right hand"]
    # the third is labelled left on purpose: its nearest training sentence (itself) says right
    held_labels = [_lab("wave-left-hand", "left_arm", "left"), _lab("walk", "lower_body"),
                   _lab("wave-left-hand", "left_arm", "left")]
    cov = nearest_coverage("body_part", train, train_labels, held, held_labels, _bag_of_words)
    assert cov.heldout == 3 and cov.train_sentences == 3 and cov.exact == 1
    assert cov.right["content"] == pytest.approx(2 / 3) and cov.right["part"] == pytest.approx(2 / 3)
    assert cov.right["side"] == pytest.approx(1 / 2) and cov.cases["side"] == 2
    assert cov.right["amount"] is None and cov.cases["amount"] == 0
    assert cov.misses[0] == ("wave your right hand", "wave your right hand", "content")
    table = coverage_table([cov], markdown=True).splitlines()
    assert cov.centroid["content"] == pytest.approx(2 / 3) and cov.centroid["side"] == pytest.approx(1 / 2)
    assert table[2] == "| body_part | nearest | 3 | 3 | 66.7 | 66.7 | 50.0 | - |"
    assert table[3] == "| body_part | centroid | 3 | 3 | 66.7 | 66.7 | 50.0 | - |"
    assert table[4].startswith("| body_part | probe | 3 | 3 |") and len(table) == 5


def test_a_sentence_shared_by_two_labels_counts_for_either():
    train, labels = ["dance", "dance"], [_lab("dance-short", "both_arms"), _lab("dance-long", "upper_body")]
    cov = nearest_coverage("body_part", train, labels, ["dance"], [_lab("dance-long", "upper_body")],
                           _bag_of_words)
    assert cov.train_sentences == 1 and cov.right["content"] == 1.0 and cov.right["part"] == 1.0


def test_text_coverage_on_real_clips_with_the_shipped_encoder(small_corpus):
    from motionrefit_addon.core.text import TextEncoder
    from motionrefit_addon.core.weights import load_manifest
    encoder = TextEncoder.from_manifest(load_manifest(None))
    results = text_coverage(encoder.embed, small_corpus, small_corpus, heldout_split="val", n_train=120,
                            n_heldout=40, seed=3)
    assert [r.kind for r in results] == list(KINDS)
    for r in results:
        assert r.heldout == 40 and 0 < r.train_sentences <= 240  # 120 draws and their mirror images
        assert r.exact == 0  # held-out phrasings never render a training sentence
        shares = list(r.right.values()) + list(r.centroid.values()) + list(r.probe.values())
        assert all(v is None or 0.0 <= v <= 1.0 for v in shares)
    assert results[0].cases["side"] > 0 and results[2].cases["amount"] == 40
    # a set measured against itself: every nearest sentence is the sentence, so everything is right
    from models.data.text_coverage import draw, triplet_config
    texts, labels, _ = draw(small_corpus, "train", "adjust", 60, 0, triplet_config(None, "adjust", False))
    self_cov = nearest_coverage("adjust", texts, labels, texts, labels, encoder.embed)
    assert self_cov.right["content"] == 1.0 and self_cov.right["amount"] == 1.0
    assert self_cov.probe["content"] > 0.9  # a linear read-out of its own training sentences
