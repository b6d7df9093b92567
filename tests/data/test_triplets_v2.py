"""Model v2's triplet augmentations on real clips: source context with a ramp-in, mirroring, source speed,
and the part labels."""
import numpy as np
import pytest

from models.data.triplets import (TripletConfig, TripletSampler, changed_parts, mirror_windows, swap_sides)
from motionrefit_addon.core.canonical import heading
from motionrefit_addon.core.skeleton import EDIT_PARTS, KEYPOINT_NAMES

PARTS = list(EDIT_PARTS)


@pytest.fixture(scope="module")
def v2(small_corpus):
    return TripletSampler(small_corpus, split="train",
                          config=TripletConfig(source_context_prob=0.5, speed_prob=0.5, mirror_prob=0.5))


def test_source_context_triplets_start_from_the_original_and_ramp_the_edit_in(v2):
    b = v2.sample(400, np.random.default_rng(0))
    sc = np.array(["source_context" in d for d in b["detail"]])
    temporal = np.array([k == "temporal" for k in b["kind"]])
    assert not (sc & temporal).any()
    assert 0.35 < sc[~temporal].mean() < 0.65
    np.testing.assert_allclose(b["edited"][sc, :2], b["original"][sc, :2], atol=1e-5)   # the source's frames
    assert np.all(b["progress"][sc] <= 0.021)                      # the sampler's first window: progress 0
    assert np.all(b["edit_weight"][sc, :2] == 0) and np.all(b["edit_weight"][sc, -1] > 0.99)
    # the edit still happens after the ramp: the last frames differ from the original as often as without
    moved = np.abs(b["edited"][:, -1] - b["original"][:, -1]).max(axis=(-1, -2)) > 0.02
    assert moved[sc].mean() > 0.6 and moved[~sc & ~temporal].mean() > 0.6
    assert np.abs(b["edited"][~sc & ~temporal, :2] - b["original"][~sc & ~temporal, :2]).max() > 0.05


def test_mirroring_swaps_sides_in_motion_words_and_labels(small_corpus):
    plain = TripletSampler(small_corpus, split="train").sample(64, np.random.default_rng(5))
    mirrored = TripletSampler(small_corpus, split="train", config=TripletConfig(mirror_prob=1.0)).sample(
        64, np.random.default_rng(5))
    np.testing.assert_allclose(mirrored["edited"], mirror_windows(plain["edited"]), atol=1e-6)
    np.testing.assert_allclose(mirror_windows(mirror_windows(plain["original"])), plain["original"])
    assert mirrored["instruction"] == [swap_sides(t) for t in plain["instruction"]]
    left, right = PARTS.index("left_arm"), PARTS.index("right_arm")
    np.testing.assert_array_equal(mirrored["parts"][:, [left, right]], plain["parts"][:, [right, left]])
    first = mirrored["edited"][:, 0].astype(np.float64)           # still canonical
    np.testing.assert_allclose(heading(first), 0.0, atol=1e-4)
    kp = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
    np.testing.assert_allclose(mirrored["edited"][..., kp["left_wrist"], 0], -plain["edited"][..., kp["right_wrist"], 0],
                               atol=1e-6)


def test_swap_sides_keeps_everything_else():
    assert swap_sides("Wave your left hand, then turn right") == "Wave your right hand, then turn left"
    assert swap_sides("a left-handed wave; Left arm higher") == "a right-handed wave; Right arm higher"
    assert swap_sides("body_part:wave-left-hand:left_arm") == "body_part:wave-right-hand:right_arm"
    assert swap_sides("drift leftwards, rightness and bright lights") == "drift rightwards, rightness and bright lights"


def test_part_labels_name_the_arm_a_body_part_edit_replaces(small_corpus):
    s = TripletSampler(small_corpus, split="train", config=TripletConfig(ratios={"body_part": 1.0}))
    b = s.sample(200, np.random.default_rng(2))
    left, right = PARTS.index("left_arm"), PARTS.index("right_arm")
    for side, col, other in (("left_arm", left, right), ("right_arm", right, left)):
        rows = np.array([d.endswith(":" + side) for d in b["detail"]])
        assert rows.sum() >= 5
        assert b["parts"][rows, col].mean() > 0.8 and b["parts"][rows, other].mean() < 0.3
    # identical windows change nothing
    none = changed_parts(np.tile([1.0, 0, 0, 0], (2, 16, 22, 1)), np.tile([1.0, 0, 0, 0], (2, 16, 22, 1)),
                         b["edited"][:2], b["edited"][:2])
    assert not none.any()


def test_speed_augmentation_plays_sources_at_other_speeds(small_corpus):
    s = TripletSampler(small_corpus, split="train")
    clips, starts = np.array([0, 0]), np.array([10, 10])
    rot, root, kp = s.windows.gather(clips, starts)
    _, _, half = s.windows.gather_scaled(clips, starts, np.array([0.5, 1.0]))
    np.testing.assert_allclose(half[1], kp[1])                                   # speed 1: exact
    np.testing.assert_allclose(half[0, ::2], kp[0, :8], atol=1e-4)              # every other frame = source
    fast = TripletSampler(small_corpus, split="train",
                          config=TripletConfig(ratios={"adjust": 1.0}, speed_prob=1.0, speed_range=(1.4, 1.4)))
    slow = TripletSampler(small_corpus, split="train",
                          config=TripletConfig(ratios={"adjust": 1.0}, speed_prob=1.0, speed_range=(0.6, 0.6)))
    path = lambda b: np.linalg.norm(np.diff(b["original"][:, :, 0, [0, 2]], axis=1), axis=-1).sum(1).mean()  # noqa: E731
    assert path(fast.sample(128, np.random.default_rng(1))) > 1.8 * path(slow.sample(128, np.random.default_rng(1)))


def test_style_matched_donors_give_the_source_its_own_style_of_the_edit(small_clips):
    """``donor_style_match_prob = 1``: a body-part edit takes its donor from the source's style wherever that
    content has one (an elderly walk waves like the elderly); 0 draws donors of any style, as before."""
    import dataclasses

    from models.data.corpus import Corpus
    extra = []
    for lab, clip in small_clips:                     # a second style of every wave: the same takes, relabelled
        if lab.content.startswith("wave"):
            extra.append((dataclasses.replace(lab, id=lab.id.replace("_normal_", "_elderly_"), style="elderly"), clip))
    corpus = Corpus.from_clips(list(small_clips) + extra)
    style = {lab.id: lab.style for lab in corpus.labels}
    only_bp = {"body_part": 1.0}

    def donors(p):
        s = TripletSampler(corpus, split="train", config=TripletConfig(ratios=only_bp, donor_style_match_prob=p))
        b = s.sample(300, np.random.default_rng(3))
        waves = np.array([d.startswith("body_part:wave") for d in b["detail"]])
        src = np.array([style[i] for i in b["source_id"]])
        tgt = np.array([style[i] for i in b["target_id"]])
        return waves, src, tgt

    waves, src, tgt = donors(1.0)
    assert waves.sum() > 50 and {"normal", "elderly"} <= set(src[waves])
    np.testing.assert_array_equal(tgt[waves], src[waves])
    waves, src, tgt = donors(0.0)
    mixed = (tgt[waves] != src[waves]).mean()
    assert 0.3 < mixed < 0.7                           # two styles per wave content: about half mismatch


def test_normal_donors_make_an_instruction_without_a_style_mean_the_neutral_take(small_clips):
    """``donor_normal_prob = 1``: every body-part donor is a normal take of its content wherever the content has
    ``donor_normal_min_takes`` of them, whatever the source's style (and ahead of ``donor_style_match_prob``); a
    content with fewer keeps donors of every style."""
    import dataclasses

    from models.data.corpus import Corpus
    extra = []
    for lab, clip in small_clips:                     # an elderly copy of every clip; one wave loses its normal takes
        extra.append((dataclasses.replace(lab, id=lab.id.replace("_normal_", "_elderly_"), style="elderly"), clip))
    kept = [(lab, clip) for lab, clip in small_clips if lab.content != "wave-left-hand"]
    corpus = Corpus.from_clips(kept + extra)
    style = {lab.id: lab.style for lab in corpus.labels}

    def donors(**kw):
        s = TripletSampler(corpus, split="train", config=TripletConfig(ratios={"body_part": 1.0}, **kw))
        b = s.sample(300, np.random.default_rng(4))
        content = np.array([d.split(":")[1] for d in b["detail"]])
        return content, np.array([style[i] for i in b["source_id"]]), np.array([style[i] for i in b["target_id"]])

    content, src, tgt = donors(donor_normal_prob=1.0, donor_style_match_prob=1.0, donor_normal_min_takes=1)
    has_normal = content != "wave-left-hand"
    assert has_normal.sum() > 50 and (~has_normal).sum() > 5 and {"normal", "elderly"} <= set(src[has_normal])
    assert (tgt[has_normal] == "normal").all()
    assert (tgt[~has_normal] == "elderly").all()
    for off in ({"donor_normal_prob": 0.0}, {"donor_normal_prob": 1.0, "donor_normal_min_takes": 1000}):
        content, src, tgt = donors(**off)
        assert 0.3 < (tgt[content != "wave-left-hand"] == "elderly").mean() < 0.7
