"""core/engine.py: edit() end to end on tiny random-weight ONNX networks, temporal edits, errors,
cancel/progress, and the full-rate detail restoration measured on a synthetic arm edit."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from motionrefit_addon.core import engine
from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.axes import MODEL_FPS
from motionrefit_addon.core.canonical import heading
from motionrefit_addon.core.clip import Clip
from motionrefit_addon.core.fk import joint_positions, keypoints
from motionrefit_addon.core.resample import resample_keypoints
from motionrefit_addon.core.skeleton import JOINT_INDEX, KEYPOINT_NAMES, Skeleton
from motionrefit_addon.demo import walk_clip

LEG_JOINTS = [JOINT_INDEX[n] for n in ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle",
                                       "right_ankle", "left_foot", "right_foot")]
LEFT_ARM_SLOTS = [KEYPOINT_NAMES.index(n) for n in ("left_elbow", "left_wrist", "left_index1", "left_ring1")]


@pytest.fixture(scope="module")
def editor(tiny_weights):
    return engine.get_editor(tiny_weights)


def _speeds(clip: Clip) -> np.ndarray:
    """(F-1,) the largest joint displacement per frame (metres)."""
    return np.linalg.norm(np.diff(joint_positions(clip), axis=0), axis=-1).max(axis=1)


# ---------------------------------------------------------------------------------------- edit
def test_edit_end_to_end(editor, walk6):
    seen = []
    out = editor.edit(walk6, "raise the left arm higher", progress=lambda f, s: seen.append((f, s)))
    assert out.num_frames == walk6.num_frames and out.fps == walk6.fps
    assert out.start_frame == walk6.start_frame and out.skeleton == walk6.skeleton
    assert out.meta["instruction"] == "raise the left arm higher" and out.meta["model_version"] == "tiny-random-test"
    assert np.isfinite(out.rotations).all() and np.isfinite(out.root_positions).all()
    assert not np.allclose(out.rotations, walk6.rotations)             # something changed
    # fingers and jaw come from the original (the keypoints do not determine them)
    for name in ("jaw", "left_index2", "right_thumb3"):
        j = JOINT_INDEX[name]
        np.testing.assert_array_equal(out.rotations[:, j], walk6.rotations[:, j])
    fractions = [f for f, _ in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and seen[-1][1] == "done"
    assert any(s == "denoising" for _, s in seen)
    # network calls: one batched cond+uncond call per step and window
    steps = editor.default_settings.steps
    assert out.meta["settings"] == editor.default_settings.as_dict()    # the settings, stored whole
    assert editor.stats.denoiser_calls == editor.stats.windows_sampled * steps > 0


def test_hold_root_path_moves_only_along_the_ground():
    rng = np.random.default_rng(3)
    original, edited = rng.normal(size=(2, 20, 28, 3))
    held = engine.hold_root_path(original, edited)
    np.testing.assert_allclose(held[:, 0, [0, 2]], original[:, 0, [0, 2]], atol=1e-12)   # the ground path
    np.testing.assert_allclose(held[:, 0, 1], edited[:, 0, 1], atol=1e-12)              # the edit's height
    np.testing.assert_allclose(held - held[:, :1], edited - edited[:, :1], atol=1e-12)  # the body as edited


def test_keep_root_path_follows_the_original_over_the_ground(editor, walk6):
    """Random tiny weights wander off anywhere; with keep_root_path the pelvis keeps the walk's ground path
    (to the fit's and detail restoration's precision), and the body is still the edit."""
    whole = dict(seed=4, clean_feet=False, affect="whole_body")   # Auto would hold the root of an arm edit
    free = editor.edit(walk6, "raise the left arm higher", editor.settings(**whole))
    held = editor.edit(walk6, "raise the left arm higher", editor.settings(keep_root_path=True, **whole))
    pelvis = lambda c: joint_positions(c)[:, JOINT_INDEX["pelvis"]]   # noqa: E731
    off = lambda c: np.linalg.norm((pelvis(c) - pelvis(walk6))[:, [0, 2]], axis=-1)   # noqa: E731 (Y-up model space)
    assert off(free).max() > 0.05
    assert off(held).max() < 0.01
    assert held.meta["settings"]["keep_root_path"] is True and free.meta["settings"]["keep_root_path"] is False
    assert not np.allclose(held.rotations, walk6.rotations)


def test_edit_is_deterministic_per_seed(editor, walk6):
    a = editor.edit(walk6, "wave", editor.settings(seed=3))
    b = editor.edit(walk6, "wave", editor.settings(seed=3))
    c = editor.edit(walk6, "wave", editor.settings(seed=4))
    np.testing.assert_array_equal(a.rotations, b.rotations)
    np.testing.assert_array_equal(a.root_positions, b.root_positions)
    assert not np.array_equal(a.rotations, c.rotations)


def test_module_level_edit_reuses_editor(tiny_weights, walk6):
    first = engine.get_editor(tiny_weights)
    out = engine.edit(walk6, "kick", engine.get_editor(tiny_weights).settings(steps=2), weights=tiny_weights)
    assert engine.get_editor(tiny_weights) is first and out.meta["settings"]["steps"] == 2
    assert "kick" in first._text_cache


def test_other_rate_and_skeleton(editor):
    """A 24 fps clip on a longer-legged skeleton keeps its rate, frame numbers and bone lengths."""
    from motionrefit_addon.core.skeleton import neutral_skeleton
    offs = np.array(neutral_skeleton().offsets)
    for name in ("left_knee", "right_knee", "left_ankle", "right_ankle"):
        offs[JOINT_INDEX[name]] *= 1.15
    offs[0, 1] += 0.12
    sk = Skeleton(offs, name="long-legs")
    clip = walk_clip(3.0, 24.0, skeleton=sk, start_frame=101)
    out = editor.edit(clip, "walk faster")
    assert (out.fps, out.start_frame, out.num_frames) == (24.0, 101, clip.num_frames)
    assert out.skeleton == sk


def test_temporal_edit_copies_outside_exactly_and_seams_are_smooth(editor, walk6):
    first, last = 41, 130                                            # clip frame numbers (start_frame 1)
    out = editor.edit(walk6, "raise the left arm higher", editor.settings(frames=(first, last)))
    ia, ib = first - walk6.start_frame, last - walk6.start_frame
    np.testing.assert_array_equal(out.rotations[:ia], walk6.rotations[:ia])
    np.testing.assert_array_equal(out.rotations[ib + 1:], walk6.rotations[ib + 1:])
    np.testing.assert_array_equal(out.root_positions[:ia], walk6.root_positions[:ia])
    np.testing.assert_array_equal(out.root_positions[ib + 1:], walk6.root_positions[ib + 1:])
    assert not np.allclose(out.rotations[ia + 20:ib - 20], walk6.rotations[ia + 20:ib - 20])
    # seams: no frame-to-frame jump bigger than the faster of the original and the edit's interior
    speeds = _speeds(out)
    limit = max(_speeds(walk6).max(), speeds[ia + 10:ib - 10].max())
    for seam in (ia, ib):
        assert speeds[seam - 3:seam + 3].max() <= 1.05 * limit


def test_temporal_edit_range_shorter_than_a_window(editor, walk6):
    out = editor.edit(walk6, "raise the left arm", editor.settings(frames=(90, 95)))
    np.testing.assert_array_equal(out.rotations[:89], walk6.rotations[:89])
    np.testing.assert_array_equal(out.rotations[95:], walk6.rotations[95:])


# -------------------------------------------------------------------------------------- errors
@pytest.mark.parametrize("text", ["", "   ", "\n\t", None, 3])
def test_blank_instruction(editor, walk6, text):
    with pytest.raises(engine.InstructionError, match="instruction"):
        editor.edit(walk6, text)
    with pytest.raises(engine.EditError):
        engine.edit(walk6, text, weights=editor)


def test_clip_too_short(editor):
    short = walk_clip(1.4, 30.0)                                      # 43 frames < 1.5 s
    with pytest.raises(engine.ClipTooShortError) as info:
        editor.edit(short, "raise the left arm")
    msg = str(info.value)
    assert "16 frames at 10 fps" in msg and "1.5 s" in msg and "46 frames at 30 fps" in msg
    assert engine.min_frames(30.0) == 46 and engine.min_frames(24.0) == 37
    editor.edit(walk_clip(1.5, 30.0), "raise the left arm", editor.settings(steps=1))  # exactly one window is fine


@pytest.mark.parametrize("frames,match", [((0, 50), "outside"), ((100, 400), "outside"), ((80, 40), "reversed"),
                                          (("a", 3), "pair"), ((1.5, 9), "pair"), (5, "pair")])
def test_bad_frame_range(editor, walk6, frames, match):
    with pytest.raises(engine.FrameRangeError, match=match):
        editor.edit(walk6, "raise the left arm", editor.settings(frames=frames))


def test_missing_weights(tmp_path, walk6):
    with pytest.raises(engine.WeightsUnavailableError, match="manifest.json is missing"):
        engine.edit(walk6, "raise the left arm", weights=tmp_path)


def test_tampered_weights_name_the_file(tiny_weights_copy, walk6):
    path = tiny_weights_copy / "denoiser.onnx"
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(engine.WeightsUnavailableError, match="denoiser.onnx.*hash mismatch"):
        engine.Editor(tiny_weights_copy)


def test_weights_without_denoiser(tiny_weights_copy, walk6):
    import json
    m = json.loads((tiny_weights_copy / "manifest.json").read_text())
    del m["files"]["denoiser"]
    (tiny_weights_copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(engine.WeightsUnavailableError, match="no trained denoiser"):
        engine.Editor(tiny_weights_copy)


def test_non_finite_model_output(tmp_path, walk6):
    pytest.importorskip("onnx")
    import json
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import tiny_weights as tw
    from motionrefit_addon.core.weights import file_entry

    folder = tw.build_tiny_weights(tmp_path / "w")
    # a denoiser whose output is NaN: prediction = original + NaN * tanh(...)
    import onnx
    from onnx import numpy_helper
    model = onnx.load(folder / "denoiser.onnx")
    for init in model.graph.initializer:
        if init.name == "scale":
            init.CopyFrom(numpy_helper.from_array(np.array(np.nan, np.float32), "scale"))
    (folder / "denoiser.onnx").write_bytes(model.SerializeToString())
    m = json.loads((folder / "manifest.json").read_text())
    m["files"]["denoiser"] = file_entry(folder, folder / "denoiser.onnx")
    (folder / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(engine.ModelOutputError, match="non-finite"):
        engine.Editor(folder).edit(walk6, "raise the left arm")


def test_cancel_event_and_callable(editor, walk6):
    before = (walk6.rotations.copy(), walk6.root_positions.copy())
    event = threading.Event()
    event.set()
    with pytest.raises(engine.Cancelled):
        editor.edit(walk6, "raise the left arm", cancel=event)
    calls = {"n": 0}

    def cancel_later():
        calls["n"] += 1
        return calls["n"] > 5
    with pytest.raises(engine.Cancelled):
        editor.edit(walk6, "raise the left arm", cancel=cancel_later)
    assert calls["n"] == 6
    np.testing.assert_array_equal(walk6.rotations, before[0])
    np.testing.assert_array_equal(walk6.root_positions, before[1])


def test_not_a_clip(editor):
    with pytest.raises(engine.EditError, match="Clip"):
        editor.edit(np.zeros((40, 55, 4)), "raise the left arm")


def test_tiny_weights_regenerate_identically(tmp_path, tiny_weights):
    pytest.importorskip("onnx")
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import tiny_weights as tw
    fresh = tw.build_tiny_weights(tmp_path / "again")
    for name in ("text_encoder.onnx", "tokenizer.json", "denoiser.onnx", "coordinator.onnx", "manifest.json"):
        assert (fresh / name).read_bytes() == (tiny_weights / name).read_bytes(), name


# ------------------------------------------------------------------ detail survives (arm edit)
def synthetic_arm_edit(model_kp: np.ndarray, degrees: float = 60.0) -> np.ndarray:
    """What a perfect "raise the left arm" model would return: only the left elbow, wrist and
    knuckles move, rotated about the left shoulder around the body's forward axis."""
    out = model_kp.copy()
    yaw = heading(model_kp)                                               # (L,)
    forward = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], axis=1)
    q = Q.from_axis_angle(forward * np.radians(degrees))
    shoulder = model_kp[:, KEYPOINT_NAMES.index("left_shoulder")]
    for slot in LEFT_ARM_SLOTS:
        out[:, slot] = shoulder + Q.rotate(q, model_kp[:, slot] - shoulder)
    return out


def leg_error_cm(original: Clip, edited: Clip) -> float:
    """Median over frames and leg joints of the full-rate position difference, centimetres."""
    d = np.linalg.norm(joint_positions(edited)[:, LEG_JOINTS] - joint_positions(original)[:, LEG_JOINTS], axis=-1)
    return float(np.median(d) * 100.0)


def _arm_edit(clip: Clip, restore_detail: bool = True, noise_m: float = 0.0) -> Clip:
    """Reconstruct ``clip`` after the synthetic arm edit; ``noise_m`` adds the small, smooth
    model-rate wobble (metres, per axis) a real model leaves on the joints it should not touch."""
    full = keypoints(clip)
    model = resample_keypoints(full, clip.fps, MODEL_FPS, length=engine.model_rate_length(clip))
    edited = synthetic_arm_edit(model)
    if noise_m:
        rng = np.random.default_rng(0)
        wobble = rng.standard_normal(edited.shape)
        wobble = (wobble + np.roll(wobble, 1, axis=0) + np.roll(wobble, -1, axis=0)) / np.sqrt(3.0)
        edited = edited + noise_m * wobble
    return engine.Editor.reconstruct(clip, model, edited, None, full_keypoints=full,
                                     restore_detail=restore_detail)


@pytest.mark.parametrize("noise_m", [0.0, 0.01])
def test_arm_edit_keeps_legs_full_rate_walk(walk6, noise_m):
    edited = _arm_edit(walk6, noise_m=noise_m)
    err = leg_error_cm(walk6, edited)
    plain = leg_error_cm(walk6, _arm_edit(walk6, restore_detail=False, noise_m=noise_m))
    print(f"\nleg median error, procedural walk, model wobble {noise_m * 100:g} cm: {err:.3f} cm with detail "
          f"restoration, {plain:.3f} cm without")
    # the wobble itself is ~1.7 cm per point: the legs are only as far off as the model moved them
    assert err < (2.0 if noise_m == 0 else 2.5)
    assert err < plain
    wrist = JOINT_INDEX["left_wrist"]
    assert np.median(joint_positions(edited)[:, wrist, 1] - joint_positions(walk6)[:, wrist, 1]) > 0.2   # arm raised


def test_arm_edit_keeps_legs_full_rate_mocap(bandai_bvh):
    """The same on real 30 fps capture (Bandai Namco, retargeted onto the neutral skeleton)."""
    from motionrefit_addon.io.bandai import load_bandai_clip
    picks = [p for p in bandai_bvh if any(k in p.name for k in ("walk", "run", "dance"))][:3] or bandai_bvh[:3]
    errs, plains = [], []
    for path in picks:
        clip = load_bandai_clip(path)
        clip = clip.slice(0, min(clip.num_frames, 300))
        for noise in (0.0, 0.01):
            errs.append(leg_error_cm(clip, _arm_edit(clip, noise_m=noise)))
            plains.append(leg_error_cm(clip, _arm_edit(clip, restore_detail=False, noise_m=noise)))
    print(f"\nleg median error, Bandai {[p.name for p in picks]} x wobble (0, 1 cm): {np.round(errs, 3)} cm "
          f"with detail restoration, {np.round(plains, 3)} cm without")
    assert max(errs[0::2]) < 2.0                      # arm edit only: legs within 2 cm
    assert max(errs[1::2]) < 2.5                      # plus the 1 cm model wobble
    assert np.mean(errs) < np.mean(plains)


def test_clean_feet_removes_sliding_the_model_adds(walk6):
    """A model that makes the planted feet slide (a slow side-to-side drift of the legs at the model
    rate): the default cleanup pins them again; clean_feet=False keeps the sliding."""
    from motionrefit_addon.core.contacts import detect_contacts

    full = keypoints(walk6)
    model = resample_keypoints(full, walk6.fps, MODEL_FPS, length=engine.model_rate_length(walk6))
    legs = [KEYPOINT_NAMES.index(n) for n in ("left_knee", "right_knee", "left_ankle", "right_ankle",
                                              "left_foot", "right_foot")]
    sliding = model.copy()
    t = np.arange(model.shape[0]) / MODEL_FPS
    sliding[:, legs, 0] += 0.03 * np.sin(2 * np.pi * 0.8 * t)[:, None]
    foot = JOINT_INDEX["left_foot"]
    planted = detect_contacts(full[:, foot], walk6.fps)            # the source's own contacts

    def skate(clip):
        p = joint_positions(clip)[:, foot]
        step = np.linalg.norm(np.delete(np.diff(p, axis=0), 1, axis=1), axis=1)
        return float(step[planted[1:] & planted[:-1]].mean() * walk6.fps)

    cleaned = engine.Editor.reconstruct(walk6, model, sliding, None, full_keypoints=full)
    raw = engine.Editor.reconstruct(walk6, model, sliding, None, full_keypoints=full, clean_feet=False)
    print(f"\nfoot skating on planted frames: source {skate(walk6):.3f} m/s, sliding edit {skate(raw):.3f} m/s, "
          f"cleaned {skate(cleaned):.3f} m/s")
    assert skate(cleaned) < 0.5 * skate(raw)


def test_upsample_smooth_interpolates_without_kinks():
    t_model = np.arange(21) / MODEL_FPS
    signal = np.stack([np.sin(2.0 * t_model), np.cos(3.0 * t_model)], axis=1)    # (21, 2)
    up = engine.upsample_smooth(signal, MODEL_FPS, 30.0, 61)
    np.testing.assert_allclose(up[::3], signal, atol=1e-12)                     # through every model frame
    t = np.arange(61) / 30.0
    truth = np.stack([np.sin(2.0 * t), np.cos(3.0 * t)], axis=1)
    lin = resample_keypoints(signal, MODEL_FPS, 30.0, length=61)
    inner = slice(3, -3)
    assert np.abs(up - truth)[inner].max() < 0.25 * np.abs(lin - truth)[inner].max()
    # acceleration stays bounded (linear interpolation spikes it at every model frame)
    assert np.abs(np.diff(up, 2, axis=0))[inner].max() < 0.5 * np.abs(np.diff(lin, 2, axis=0))[inner].max()
    assert engine.upsample_smooth(signal[:1], MODEL_FPS, 30.0, 4).shape == (4, 2)


def test_detail_follows_a_turned_body(walk6):
    """If the edit turns the whole body (a heading change), the restored detail turns with it: the
    result is the original's full-rate motion, rotated."""
    from motionrefit_addon.core.canonical import yaw_matrix
    full = keypoints(walk6)
    model = resample_keypoints(full, walk6.fps, MODEL_FPS, length=engine.model_rate_length(walk6))
    rot = yaw_matrix(np.radians(50.0))
    turned = model @ rot.T
    out, weights = engine.restore_full_rate(full, walk6.fps, model, turned)
    assert weights[:, 1:].min() > 0.999                                # limbs unchanged relative to the body
    np.testing.assert_allclose(out[:, 1:], full[:, 1:] @ rot.T, atol=1e-9)
    assert np.abs(out[:, 0] - full[:, 0] @ rot.T).max() < 0.005        # the pelvis path: its sway is a change


def test_the_manifest_gradient_convention_picks_the_guidance_rule(tiny_weights_copy, walk6):
    """Weights that do not say keep the first rule (the coordinator asked about x0-hat at t = 0 in each of the
    last steps); ``constants.coordinator_gradient: "logit"`` runs model v2's rule (asked about the updated window
    at its own step, never after the last step)."""
    import json

    from motionrefit_addon.core.schedulers import DDIMScheduler

    def asked_steps(folder):
        ed = engine.Editor(folder)
        seen = []
        graph = ed.coordinator_grad_fn

        def spy(x, t):
            seen.append(int(t[0]))
            return graph(x, t)
        ed.coordinator_grad_fn = spy
        out = ed.edit(walk6, "raise the left arm", ed.settings(steps=10, coordinator_strength=0.5,
                                                                coordinator_steps=3, coordinator_t_max=None))
        return ed, seen, out

    legacy, seen_legacy, out_legacy = asked_steps(tiny_weights_copy)
    assert legacy.coordinator_gradient == "probability"
    windows = legacy.stats.windows_sampled
    assert seen_legacy == [0, 0, 0] * windows
    manifest = json.loads((tiny_weights_copy / "manifest.json").read_text())
    manifest["constants"]["coordinator_gradient"] = "logit"
    (tiny_weights_copy / "manifest.json").write_text(json.dumps(manifest))
    v2, seen_v2, out_v2 = asked_steps(tiny_weights_copy)
    ts = [int(t) for t in DDIMScheduler().set_timesteps(10)]            # ..., 22, 11, 0
    assert v2.coordinator_gradient == "logit" and seen_v2 == [ts[-2], ts[-1]] * windows
    assert not np.allclose(keypoints(out_legacy), keypoints(out_v2))
