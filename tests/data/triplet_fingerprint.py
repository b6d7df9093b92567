"""A compact fingerprint of ``TripletSampler.sample`` output, to pin the training triplets of the default
length (``tests/data/golden_triplets.json`` was written by the code before sequence triplets existed).

Per triplet: the instruction, kind and detail strings exactly, and per-frame sums of the edited and original
keypoints (plus progress, edit weights and part labels), so a change in what training samples (another
random draw, another frame, another blend) moves the numbers by far more than the tolerance while float
rounding across machines does not."""
from __future__ import annotations

import numpy as np

#: the configurations pinned: the first models' default, model v2's recipe up to session 11 (models/configs/v2.json,
#: before donor_normal_prob), the no-MotionCutMix ablation and each kind alone
CONFIGS = {
    "default": {},
    "v2": {"source_context_prob": 0.5, "speed_prob": 0.5, "mirror_prob": 0.5},
    "fixed_pairs_only": {"fixed_pairs_only": True},
    "body_part": {"ratios": {"body_part": 1.0}},
    "style": {"ratios": {"style": 1.0}},
    "adjust": {"ratios": {"adjust": 1.0}},
    "temporal": {"ratios": {"temporal": 1.0}, "source_context_prob": 0.5},
}
SAMPLES = 16
SEED = 11


def fingerprint(batch: dict) -> dict:
    edited = np.asarray(batch["edited"], np.float64)
    original = np.asarray(batch["original"], np.float64)
    return {
        "instruction": list(batch["instruction"]),
        "kind": list(batch["kind"]),
        "detail": list(batch["detail"]),
        "source_id": list(batch["source_id"]),
        "target_id": list(batch["target_id"]),
        "shape": list(edited.shape),
        "edited_frame_sums": np.round(edited.sum(axis=(2, 3)), 5).tolist(),
        "original_frame_sums": np.round(original.sum(axis=(2, 3)), 5).tolist(),
        "edited_abs_sums": np.round(np.abs(edited).sum(axis=(1, 2, 3)), 4).tolist(),
        "progress": np.round(np.asarray(batch["progress"], np.float64), 6).tolist(),
        "edit_weight_sums": np.round(np.asarray(batch["edit_weight"], np.float64).sum(axis=1), 5).tolist(),
        "parts": np.asarray(batch["parts"]).astype(int).tolist(),
    }


def fingerprints(corpus) -> dict:
    from models.data.triplets import TripletConfig, TripletSampler

    out = {}
    for name, cfg in CONFIGS.items():
        sampler = TripletSampler(corpus, split="train", config=TripletConfig.from_dict(cfg))
        out[name] = fingerprint(sampler.sample(SAMPLES, np.random.default_rng(SEED)))
    return out
