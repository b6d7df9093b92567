"""Captured-walk edits through the add-on's reconstruction (real clip, numpy "model"), the walk measures, the
part head's ONNX file format (a real exported graph), and the "done when" table and results page."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from models.eval import walks as W
from models.eval.measures import wrist_swing
from tests.eval.conftest import copy_source_networks


def _fake_embed(texts):
    return np.stack([np.full(384, (hash(t) % 7) / 7, np.float32) for t in texts])


def test_a_model_that_copies_its_source_keeps_the_walk(small_clips, shipped_constants):
    """Through the sampler and Editor.reconstruct (foot cleanup, fit): legs stay within the fit's error and the
    walk ends where it did."""
    clips = [(lab.id, clip) for lab, clip in small_clips if lab.id == "dataset-2_walk_normal_001"]
    edits = W.edit_walks(copy_source_networks(shipped_constants), clips, _fake_embed, run=0,
                         instructions=("wave with the right hand", "raise your left hand"))
    assert len(edits) == 2 and edits[0]["edited"].shape == edits[0]["source"].shape
    ref = {s: {"frequency_hz": 1.6, "amplitude_cm": 10.0, "wave_band": W.wave_band(1.6), "wave_band_cm": 10.0}
           for s in ("left", "right")}
    m = W.measure_walk_edits(edits, ref)
    assert m["Legs cm"] < 2.0
    assert m["End ÷ source"] == pytest.approx(1.0, abs=0.03) and m["End within 15 %"] == 100.0
    assert len([e for e in m["edits"] if "frequency_hz" in e]) == 1      # only the wave is a wave


def test_the_auto_row_holds_what_affect_holds(small_clips, shipped_constants):
    """A "model" that drifts the root: alone the walk ends elsewhere; with an Affect that frees the right arm only
    (as Auto does for a right-hand wave) the legs and the root are the source's."""
    from motionrefit_addon.core.affect import resolve_affect

    clips = [(lab.id, clip) for lab, clip in small_clips if lab.id == "dataset-2_walk_normal_001"]
    net = copy_source_networks(shipped_constants, pelvis_drift=0.02)
    texts = ("wave with the right hand",)
    alone = W.edit_walks(net, clips, _fake_embed, run=0, instructions=texts)[0]
    held = W.edit_walks(net, clips, _fake_embed, run=0, instructions=texts,
                        affect=lambda t: resolve_affect("right_arm", t))[0]
    assert alone["affect"] is None and held["affect"] == ["right_arm"]
    assert np.linalg.norm(alone["edited"][-1, 0] - alone["source"][-1, 0]) > 0.1
    np.testing.assert_allclose(held["edited"][:, list(W.X.LEG_KEYPOINTS) + [0]],
                               held["source"][:, list(W.X.LEG_KEYPOINTS) + [0]], atol=1e-6)


def test_walk_measures_on_a_constructed_wave():
    from motionrefit_addon.core.clip import Clip
    from motionrefit_addon.core.fk import keypoints

    kp = keypoints(Clip.rest(1))[0]
    t = np.arange(90) / 30.0
    src = np.repeat(kp[None], 90, axis=0) + np.stack([np.zeros(90), np.zeros(90), 1.0 * t], -1)[:, None]
    wave = src.copy()
    wave[:, 21] = src[:, 17] + np.stack([0.08 * np.sin(2 * np.pi * 1.6 * t), np.full(90, 0.4), np.zeros(90)], -1)
    fast = src.copy()
    fast[..., 2] *= 1.5
    ref = {s: {"frequency_hz": 1.6, "amplitude_cm": 8.0, "wave_band": W.wave_band(1.6), "wave_band_cm": 8.0}
           for s in ("left", "right")}
    m = W.measure_walk_edits([{"clip": "c", "instruction": "wave with the right hand", "source": src, "edited": wave},
                              {"clip": "c", "instruction": "raise your left hand", "source": src, "edited": fast}], ref)
    assert m["Wave Hz ÷ captured"] == pytest.approx(1.0, abs=0.05)
    assert m["Wave cm ÷ captured"] == pytest.approx(1.0, abs=0.1)
    assert m["Wave-band cm ÷ captured"] == pytest.approx(1.0, abs=0.1)
    assert m["End within 15 %"] == 50.0
    assert m["Legs cm"] > 10.0        # the median of 0 and the faster walk's legs
    assert wrist_swing(wave, "right", 30.0)["raised"]
    # a raised arm swaying as far but at half the frequency: as large a swing, none of it a wave's
    sway = src.copy()
    sway[:, 21] = src[:, 17] + np.stack([0.08 * np.sin(2 * np.pi * 0.8 * t), np.full(90, 0.4), np.zeros(90)], -1)
    m = W.measure_walk_edits([{"clip": "c", "instruction": "wave with the right hand", "source": src, "edited": sway}],
                             ref)
    assert m["Wave cm ÷ captured"] == pytest.approx(1.0, abs=0.1)
    assert m["Wave-band cm ÷ captured"] < 0.2


def test_the_captured_wave_reference_reads_real_waves(bandai_dir, tmp_path):
    """On real captured normal waves (prepared as `models.data prepare` does): a wave's frequency, its band
    (the frequencies the frequency target accepts) and most of its swing inside that band."""
    from models.data.corpus import prepare

    stems = ("dataset-2_wave-left-hand_normal_001", "dataset-2_wave-right-hand_normal_001", "dataset-2_walk_normal_001")
    prepare(bandai_dir, tmp_path, processes=1, progress=False,
            files=[bandai_dir / "dataset-2" / "data" / f"{s}.bvh" for s in stems])
    ref = W.captured_wave_reference(tmp_path)
    for side in ("left", "right"):
        r = ref[side]
        assert r["clips"] == 1 and 1.2 < r["frequency_hz"] < 2.2
        assert r["wave_band"] == pytest.approx(W.wave_band(r["frequency_hz"]))
        assert r["wave_band"] == pytest.approx((0.7 * r["frequency_hz"], 1.3 * r["frequency_hz"]))
        assert 0.9 * r["amplitude_cm"] < r["wave_band_cm"] <= r["amplitude_cm"] + 1e-9   # a wave swings at its frequency


# -- part head -----------------------------------------------------------------------------------------
def _export_head(folder, weight: np.ndarray):
    """A real ONNX part head: sigmoid(text @ weight), (B, 384) -> (B, 5), with its manifest entry."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")

    class Head(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.as_tensor(weight, dtype=torch.float32))

        def forward(self, text):
            return torch.sigmoid(text @ self.w)

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "part_head.onnx"
    torch.onnx.export(Head(), (torch.zeros(2, 384),), str(path), input_names=["text"], output_names=["parts"],
                      dynamic_axes={"text": {0: "B"}, "parts": {0: "B"}}, dynamo=False)
    entry = {"path": "part_head.onnx", "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
             "bytes": path.stat().st_size}
    (folder / "manifest.json").write_text(json.dumps({"files": {"part_head": entry}}))
    return path


def test_part_head_file_format_and_accuracy(tmp_path, small_corpus):
    from models.eval.part_head import PartHead, evaluate_part_head, find_part_head, part_test_cases

    (tmp_path / "none").mkdir()
    (tmp_path / "none" / "manifest.json").write_text(json.dumps({"files": {}}))
    assert find_part_head(tmp_path / "none") is None
    assert evaluate_part_head(tmp_path / "none", _fake_embed)["status"].startswith("skipped")
    weight = np.zeros((384, 5), np.float32)
    weight[0] = [8.0, -8.0, -8.0, -8.0, -8.0]        # text[0] > 0 -> left arm only
    path = _export_head(tmp_path / "w", weight)
    assert find_part_head(tmp_path / "w") == path
    text = np.zeros((2, 384), np.float32)
    text[0, 0] = 1.0
    probs = PartHead(path)(text)
    assert probs.shape == (2, 5) and probs[0, 0] > 0.99 and probs[1].max() == pytest.approx(0.5)
    # a head that always says "left arm only" against real test-split labels
    data = part_test_cases(lambda t: np.tile(text[:1], (len(t), 1)), 32, split="test", corpus=small_corpus)
    out = evaluate_part_head(tmp_path / "w", lambda t: np.tile(text[:1], (len(t), 1)), 32, split="test",
                             corpus=small_corpus)
    only_left = (data["parts"] == np.array([1, 0, 0, 0, 0])).all(axis=1).mean() * 100
    assert out["status"] == "ok" and out["accuracy"]["exact"] == pytest.approx(only_left)
    # columns in another order, as constants.edit_parts says: the accuracy is the same after reordering
    manifest = json.loads((tmp_path / "w" / "manifest.json").read_text())
    weight2 = weight[:, [4, 0, 1, 2, 3]]
    path2 = _export_head(tmp_path / "w2", weight2)
    m2 = json.loads((tmp_path / "w2" / "manifest.json").read_text())
    m2["constants"] = {"edit_parts": ["root", "left_arm", "right_arm", "legs", "head_torso"]}
    (tmp_path / "w2" / "manifest.json").write_text(json.dumps(m2))
    out2 = evaluate_part_head(tmp_path / "w2", lambda t: np.tile(text[:1], (len(t), 1)), 32, split="test",
                              corpus=small_corpus)
    assert out2["accuracy"] == out["accuracy"] and path2.is_file() and manifest["files"]
    m2["constants"] = {"edit_parts": ["root", "left_arm", "right_arm", "legs", "hands"]}
    (tmp_path / "w2" / "manifest.json").write_text(json.dumps(m2))
    with pytest.raises(ValueError, match="permutation"):
        evaluate_part_head(tmp_path / "w2", lambda t: np.tile(text[:1], (len(t), 1)), 32, split="test",
                           corpus=small_corpus)
    path.write_bytes(path.read_bytes() + b"x")          # altered after export
    with pytest.raises(ValueError, match="sha256"):
        find_part_head(tmp_path / "w")


# -- done-when table and the page ----------------------------------------------------------------------
def _results(r1=(50.0, 52.0), mdm=(40.0, 44.0), drift=(3.0, 6.5)):
    base = {"E2T R@1": 0.0, "FS": 0.9, "Err cm": 1.0, "Err root cm": 1.0, "Err pose cm": 1.0, "Moved root cm": 1.0,
            "Moved pose cm": 1.0, "Moved ÷ real": 1.1, "Root drift cm": 0.0}
    runs = lambda **kw: [{**base, **{k: v[i] for k, v in kw.items()}} for i in range(2)]   # noqa: E731
    return {"sequence": {
        "body_part": {"per_run": {"full": runs(**{"E2T R@1": r1}), "mdm_bp": runs(**{"E2T R@1": mdm})}},
        "style": {"per_run": {"full": runs(**{"E2T R@1": (70.0, 70.0), "FS": (0.8, 0.8)})}},
        "adjust": {"per_run": {"full": runs(**{"E2T R@1": (80.0, 80.0), "Root drift cm": drift})},
                   "keeps_root_cases": 9}},
        "walks": {"runs": [{"Legs cm": 3.0, "End ÷ source": 1.2, "Wave Hz ÷ captured": 0.9,
                            "Wave cm ÷ captured": 0.5, "Wave Hz": 1.5, "Wave cm": 5.0}] * 2,
                  "clips": ["a"], "instructions": ["x"],
                  "reference": {s: {"frequency_hz": 1.6, "amplitude_cm": 10.0, "clips": 3} for s in ("left", "right")}},
        "sides": {"edits": [95.0, 85.0], "real": 100.0, "cases": 32, "left": 16, "right": 16},
        "part_head": {"status": "skipped: no part head"}}


def test_done_when_pass_fail_and_ci():
    from models.eval.done_when import done_when, markdown

    rows = {r["target"]: r for r in done_when(_results())}
    assert rows["body part E2T R@1 ≥ 45"]["pass"] is True
    diff = rows["body part R@1 ≥ inpainting with the GT mask + 5"]
    assert diff["pass"] is True and diff["mean"] == pytest.approx(9.0)
    assert rows["style foot score ≥ 0.85"]["pass"] is False and rows["style E2T R@1 ≥ 65"]["pass"] is True
    drift = rows["adjustments keeping the root: root drift ≤ 5 cm"]
    assert drift["pass"] is True and "CI crosses the target" in drift["note"] and "9 cases" in drift["note"]
    assert rows["captured walks: end distance within 15 % of the source's (median ratio)"]["pass"] is False
    assert rows["wave amplitude within 30 % of captured waves (median ratio)"]["pass"] is False
    assert rows["wave frequency within 30 % of captured waves (median ratio)"]["pass"] is True
    band = "wave amplitude at the captured waves' frequency (± 30 %) within 30 % of theirs (median ratio)"
    assert rows[band]["value"] == "not measured"          # results from before the wave-band measure
    later = _results()
    later["walks"]["runs"] = [dict(r, **{"Wave-band cm ÷ captured": 0.45}) for r in later["walks"]["runs"]]
    for ref in later["walks"]["reference"].values():
        ref.update(wave_band=(1.12, 2.08), wave_band_cm=9.0)
    got = {r["target"]: r for r in done_when(later)}[band]
    assert got["pass"] is False and got["mean"] == pytest.approx(0.45) and "9.0 cm in 1.12–2.08 Hz" in got["note"]
    assert rows["Err and Moved split into root and pose columns"]["pass"] is True
    lr = rows["left/right: the named side's arm changes, ≥ 90 % of one-sided body-part cases"]
    assert lr["pass"] is True and "CI crosses" in lr["note"]
    table = markdown(done_when(_results(r1=(40.0, 41.0))))
    assert "| body part E2T R@1 ≥ 45 | 40.5 ± 0.7 | FAIL |" in table
    none = {r["target"]: r for r in done_when({})}
    assert none["body part E2T R@1 ≥ 45"]["value"] == "not measured" and none["body part E2T R@1 ≥ 45"]["pass"] is None
    assert "Affect = Auto" not in drift["note"]


def test_done_when_judges_the_model_alone_and_notes_affect_auto():
    """The Affect = Auto row (the add-on's default) is shown beside a target, never judged in its place."""
    from models.eval.done_when import done_when

    results = _results(drift=(7.0, 7.2))
    auto = [dict(r, **{"Root drift cm": 0.0, "Moved ÷ real": 0.6}) for r in results["sequence"]["adjust"]["per_run"]["full"]]
    results["sequence"]["adjust"]["per_run"]["auto"] = auto
    results["walks"]["auto_runs"] = [dict(r, **{"Legs cm": 0.0}) for r in results["walks"]["runs"]]
    rows = {r["target"]: r for r in done_when(results)}
    drift = rows["adjustments keeping the root: root drift ≤ 5 cm"]
    assert drift["pass"] is False and drift["mean"] == pytest.approx(7.1)
    assert "9 cases" in drift["note"] and "Affect = Auto (the default): 0.0 ± 0.0" in drift["note"]
    assert "Affect = Auto (the default): 0.60 ± 0.00" in rows["adjustment Moved ÷ real Moved ≤ 1.3"]["note"]
    assert "Affect = Auto" not in rows["style Moved ÷ real Moved ≤ 1.3"]["note"]
    legs = rows["captured walks, arm instruction: legs move ≤ 5 cm (median, world)"]
    assert legs["mean"] == pytest.approx(3.0) and "Affect = Auto (the default): 0.0 ± 0.0" in legs["note"]


def test_task_rows():
    from models.eval.__main__ import task_rows

    assert task_rows("body_part") == ["real", "mdm_bp", "no_coord", "full", "auto"]
    assert task_rows("style") == ["real", "no_coord", "full", "auto"]
    assert task_rows("style", all_rows=True) == ["real", "mdm_bp", "no_mcm", "no_coord", "full", "auto"]
    assert task_rows("adjust", ["auto", "full"]) == ["real", "full", "auto"]


def test_results_page_renders_from_json(tmp_path):
    from models.eval.results_doc import rerender

    data = {"settings": {"runs": 2, "cases": 32, "windows": 3, "frames": 44, "label": "Baseline: test",
                         "command": "python -m models.eval --quick",
                         "models": {"full": {"weights": "w", "model_version": "step-1"}}},
            "evaluator": {}, "issue11": _results()}
    data["issue11"]["sequence"]["adjust"]["rows"] = [
        {"method": "full", "status": "ok", "seconds": 3.0,
         "metrics": {"E2T R@1": {"mean": 80.0, "ci95": 1.0}, "Root drift cm": {"mean": 5.25, "ci95": 2.25},
                     "Err root cm": {"mean": None, "ci95": None}}}]
    (tmp_path / "results.json").write_text(json.dumps(data))
    rerender(tmp_path / "results.json", tmp_path / "results.md")
    page = (tmp_path / "results.md").read_text()
    assert page.index("## Issue 11: done when") < page.index("## Multi-window cases")
    assert "> **Baseline: test**" in page and "**step-1**" in page
    assert "| Ours (full) | – | – | – | 80.00 ± 1.00 |" in page
    assert "Ours (full) 5.2 ± 2.2 cm" in page or "Ours (full) 5.3 ± 2.2 cm" in page
    assert "## Captured walks" in page and "## Left/right" in page
    assert "| model alone (Affect = Whole body) | 3.0" in page and "| Affect = Auto" not in page
    data["issue11"]["walks"]["auto_runs"] = [dict(data["issue11"]["walks"]["runs"][0], **{"Legs cm": 0.0})] * 2
    data["issue11"]["walks"]["auto_parts"] = {"x": ["right_arm"]}
    (tmp_path / "results.json").write_text(json.dumps(data))
    rerender(tmp_path / "results.json", tmp_path / "results.md")
    page = (tmp_path / "results.md").read_text()
    assert "| Affect = Auto (the product default) | 0.0" in page and "'x' → right_arm" in page


def test_walk_edits_take_the_commands_steps_and_guidance(small_clips, shipped_constants, monkeypatch):
    """``models.eval --guidance/--steps`` reach the captured-walk edits too (not only the test cases)."""
    import motionrefit_addon.core.sampler as S

    seen = []
    real = S.edit_keypoints
    monkeypatch.setattr(S, "edit_keypoints", lambda *a, **k: seen.append(a[5]) or real(*a, **k))
    clips = [(lab.id, clip) for lab, clip in small_clips if lab.id == "dataset-2_walk_normal_001"]
    net = copy_source_networks(shipped_constants)
    W.edit_walks(net, clips, _fake_embed, run=0, instructions=("raise your left hand",), guidance=3.5, steps=7)
    W.edit_walks(net, clips, _fake_embed, run=0, instructions=("raise your left hand",))
    assert (seen[0].guidance, seen[0].steps) == (3.5, 7)
    assert (seen[1].guidance, seen[1].steps) == (net.settings.guidance, net.settings.steps)
