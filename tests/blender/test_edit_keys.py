"""Keys an animator can keep (``blender/edit_keys.py`` through ``write_edited_action``), on real bpy 4.2 / 5.0 / 5.2.

The source action is keyed by hand the way an animator keys (sparse Bézier keys with non-default handles, a
CONSTANT and an easing segment, an Euler bone past 360 degrees, a curve with a modifier, a custom property);
the edit is the engine's kind of result (the clip read back, changed inside the range with the engine's own seam
fade, :func:`core.engine.seam_weights`), so every number here comes from Blender's own F-curve evaluation."""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender import compat  # noqa: E402
from motionrefit_addon.blender.action_io import read_action  # noqa: E402
from motionrefit_addon.blender.edited_action import write_edited_action  # noqa: E402
from motionrefit_addon.blender.neutral_rig import create_neutral_rig  # noqa: E402
from motionrefit_addon.blender.rig import detect_rig  # noqa: E402
from motionrefit_addon.core import quaternion as Q  # noqa: E402
from motionrefit_addon.core.engine import seam_weights  # noqa: E402
from motionrefit_addon.core.settings import EditSettings  # noqa: E402
from motionrefit_addon.core.skeleton import JOINT_INDEX  # noqa: E402

pytestmark = pytest.mark.blender

KEY_FRAMES = (1, 22, 47, 70, 96, 120)
HAND_KEYED = ("left_shoulder", "left_elbow", "spine1", "right_knee", "neck")
EDITED = ("left_shoulder", "left_elbow")     # the bones the edit turns (plus the pelvis: it moves up)
FLOAT32 = 2e-6


def _hand_keyed_rig(scene, boundary=("BEZIER", "BEZIER")):
    """A neutral rig keyed by hand: see the module docstring; ``boundary``: the interpolation of the left
    shoulder's segments across frames 40 and 90 (keys 22 and 70). Returns ``(obj, rig, action)``."""
    scene.render.fps = 30
    obj = create_neutral_rig(scene, name="rig")
    rig = detect_rig(obj)
    obj.pose.bones[rig.bone_names["left_elbow"]].rotation_mode = "XZY"
    rng = np.random.default_rng(11)
    for f in KEY_FRAMES:
        for joint in HAND_KEYED:
            pb = obj.pose.bones[rig.bone_names[joint]]
            if pb.rotation_mode == "QUATERNION":
                pb.rotation_quaternion = Q.from_axis_angle(rng.uniform(-1, 1, 3) * 0.5)
                pb.keyframe_insert("rotation_quaternion", frame=f, group=pb.name)
            else:   # an Euler bone past a full turn: the new keys must continue its branch
                pb.rotation_euler = tuple(rng.uniform(-0.5, 0.5, 3) + np.array([2 * np.pi, 0.0, 0.0]))
                pb.keyframe_insert("rotation_euler", frame=f, group=pb.name)
        pelvis = obj.pose.bones[rig.bone_names["pelvis"]]
        pelvis.location = tuple(rng.normal(size=3) * 0.05)
        pelvis.keyframe_insert("location", frame=f, group=pelvis.name)
        obj["energy"] = float(rng.uniform(0, 1))
        obj.keyframe_insert('["energy"]', frame=f)
    action = obj.animation_data.action
    action.name = "hand keyed"
    for fc in compat.action_fcurves(action, obj):
        points = fc.keyframe_points
        for k, kp in enumerate(points):
            if k % 3 == 0:      # hand-pulled handles
                kp.handle_left_type = kp.handle_right_type = "FREE"
                kp.handle_right = (kp.handle_right[0] + 3.0, kp.handle_right[1] + 0.15)
                kp.handle_left = (kp.handle_left[0] - 1.0, kp.handle_left[1] - 0.05)
            elif k % 3 == 1:
                kp.handle_left_type = kp.handle_right_type = "ALIGNED"
                kp.handle_right = (kp.handle_right[0] + 2.0, kp.handle_right[1] + 0.1)
        if '"neck"' in fc.data_path:
            points[1].interpolation = "CONSTANT"
            points[3].interpolation = "SINE"
            points[3].easing = "EASE_IN_OUT"
            fc.modifiers.new("NOISE").strength = 0.05
        if fc.data_path.endswith("location") and fc.array_index == 1:
            fc.extrapolation = "LINEAR"
        if '"left_shoulder"' in fc.data_path:
            points[1].interpolation, points[3].interpolation = boundary
        fc.update()
    return obj, rig, action


def _edit(clip, frames):
    """The engine's kind of result: the left arm turned (and the pelvis raised) inside ``frames``, faded in and
    out with the engine's seam weights, the source exactly outside."""
    span = None if frames is None else (frames[0] - clip.start_frame, frames[1] - clip.start_frame)
    w = seam_weights(clip.num_frames, clip.fps, span)
    bump = 0.5 + np.sin(np.linspace(0.0, 3.0 * np.pi, clip.num_frames)) ** 2
    rot = clip.rotations.copy()
    for joint, amount in zip(EDITED, (0.9, 0.6)):
        turn = Q.from_axis_angle(np.outer(w * amount * bump, [0.0, 0.3, 1.0]))
        rot[:, JOINT_INDEX[joint]] = Q.multiply(rot[:, JOINT_INDEX[joint]], turn)
    root = clip.root_positions.copy()
    root[:, 1] += 0.06 * w * bump
    return rot, root


def _edited_result(clip, frames, **settings):
    rot, root = _edit(clip, frames)
    s = EditSettings(frames=frames, **settings)
    return clip.with_(rotations=rot, root_positions=root,
                      meta={**clip.meta, "instruction": "raise the left arm", "settings": s.as_dict()})


def _curves(action, obj):
    return {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(action, obj)}


def _keys(fc):
    return [(tuple(k.co), tuple(k.handle_left), tuple(k.handle_right), k.interpolation, k.handle_left_type,
             k.handle_right_type, k.easing) for k in fc.keyframe_points]


def _pose_errors(obj, new, edited):
    back = read_action(obj, new, (edited.start_frame, edited.start_frame + edited.num_frames - 1))
    deg = np.degrees(Q.angle_between(back.rotations, edited.rotations)).max(axis=1)
    cm = 100.0 * np.linalg.norm(back.root_positions - edited.root_positions, axis=-1)
    return deg, cm


EASING = ("SINE", "QUAD", "CUBIC", "QUART", "QUINT", "EXPO", "CIRC", "BACK", "BOUNCE", "ELASTIC")


@pytest.mark.parametrize("boundary", [("BEZIER", "BEZIER"), ("LINEAR", "CONSTANT"), ("SINE", "BOUNCE")])
def test_range_edit_keeps_the_source_keys_outside_and_reduces_inside(empty_blend, capsys, boundary):
    obj, rig, source = _hand_keyed_rig(empty_blend, boundary)
    clip = read_action(obj, source)
    a, b = 40, 90
    edited = _edited_result(clip, (a, b))
    new = write_edited_action(obj, source, edited)
    src, got = _curves(source, obj), _curves(new, obj)
    assert set(got) == set(src)                                   # no curve added for an unchanged channel

    edited_paths = {compat.bone_data_path(rig.bone_names[j], p) for j in EDITED
                    for p in ("rotation_quaternion", "rotation_euler")}
    edited_paths.add(compat.bone_data_path(rig.bone_names["pelvis"], "location"))
    for key, fc in src.items():
        new_fc = got[key]
        old, now = _keys(fc), _keys(new_fc)
        if key[0] not in edited_paths:                            # unchanged: the source's curve, copied
            assert now == old, key
            assert [m.type for m in new_fc.modifiers] == [m.type for m in fc.modifiers]
            assert new_fc.extrapolation == fc.extrapolation
            continue
        assert new_fc.extrapolation == fc.extrapolation
        before = [k for k in old if k[0][0] < a]
        after = [k for k in old if k[0][0] > b]
        source_frames = {k[0][0] for k in old}
        new_before = [k for k in now if k[0][0] < a - 1 and k[0][0] in source_frames]
        new_after = [k for k in now if k[0][0] > b + 1 and k[0][0] in source_frames]
        eased = [k for k in now if (k[0][0] < a - 1 or k[0][0] > b + 1) and k[0][0] not in source_frames]
        # a boundary segment with an easing interpolation is keyed on each whole frame up to the range instead
        assert all(k[3] == "LINEAR" and float(k[0][0]).is_integer() for k in eased)
        right_cut = old[old.index(after[0]) - 1][3]     # the interpolation of the segment running into b + 1
        assert bool(eased) == (before[-1][3] in EASING or right_cut in EASING)
        cut_before = before[-1][3] in EASING           # the cut easing segment became LINEAR keys
        assert [k[3::3] for k in new_before[:-1]] == [k[3::3] for k in before[:-1]]
        assert new_before[-1][3] == ("LINEAR" if cut_before else before[-1][3])
        # ... and its handles, except the one handle of the last key before / first key after the range that
        # faces into it: cut where the range starts (same direction, shorter), so the curve keeps its shape
        assert [k[1:] for k in new_before[:-1]] == [k[1:] for k in before[:-1]]
        assert [k[1:] for k in new_after[1:]] == [k[1:] for k in after[1:]]
        # (Blender re-aligns an ALIGNED key's other handle after the cut: the same point to float32 precision)
        np.testing.assert_allclose(new_before[-1][1], before[-1][1], atol=FLOAT32)
        np.testing.assert_allclose(new_after[0][2], after[0][2], atol=FLOAT32)
        for old_key, new_key, h in ((before[-1], new_before[-1], 2), (after[0], new_after[0], 1)):
            if old_key[3] != "BEZIER" and h == 2:
                continue
            u = np.subtract(old_key[h], old_key[0])
            v = np.subtract(new_key[h], new_key[0])
            assert abs(u[0] * v[1] - u[1] * v[0]) <= 1e-4 * np.linalg.norm(u) ** 2 and u @ v > 0
            assert np.linalg.norm(v) <= np.linalg.norm(u) + 1e-5
        # the curve outside the range: Blender evaluates the source's values, sub-frames too (whole frames
        # where an easing segment was cut)
        xs = np.concatenate([np.linspace(-5.0, a - 1, 400), np.linspace(b + 1, 130.0, 400)])
        if eased:
            xs = np.concatenate([np.arange(-5.0, a), np.arange(b + 1, 131.0)])
        diff = max(abs(fc.evaluate(x) - new_fc.evaluate(x)) for x in xs)
        assert diff <= 2e-6, (key, diff)
        # a smooth seam: the same slope on both sides of the boundary keys (where the source is smooth there)
        for x in [f for f, ipo in ((a - 1, before[-1][3]), (b + 1, right_cut)) if ipo not in EASING]:
            left = (new_fc.evaluate(x) - new_fc.evaluate(x - 1e-2)) / 1e-2
            right = (new_fc.evaluate(x + 1e-2) - new_fc.evaluate(x)) / 1e-2
            assert abs(left - right) <= 0.02 * max(1.0, abs(left)), (key, x, left, right)
        # inside: Bézier keys, far fewer than frames
        inside = [k for k in now if a <= k[0][0] <= b]
        assert all(k[3] == "BEZIER" and k[4] == k[5] == "ALIGNED" for k in inside)
        assert len(inside) < (b - a + 1) / 2

    deg, cm = _pose_errors(obj, new, edited)
    inside = (clip.frame_numbers >= a) & (clip.frame_numbers <= b)
    assert deg[~inside].max() < 1e-4 and cm[~inside].max() < 1e-4          # outside: the source's pose
    assert deg[inside].max() <= 0.5 + 1e-3 and cm[inside].max() <= 0.5 + 1e-3
    report = new["motionrefit"]["keys"].to_dict()
    assert report["channels_keyed"] == 3 and report["range_frames"] == b - a + 1
    assert report["max_error_deg"] <= 0.5 and report["max_error_cm"] <= 0.5
    # Blender's evaluation of the new keys is the reducer's curve model: the pose errors are the ones it measured
    assert abs(deg[inside].max() - report["max_error_deg"]) < 0.01 and abs(cm[inside].max() - report["max_error_cm"]) < 0.01
    assert report["range_keys"] * 4 < report["range_keys_unreduced"]
    with capsys.disabled():
        print(f"\nRange {a}-{b}: {report['range_keys']} keys inside the range on the {report['channels_keyed']} "
              f"changed channels (unreduced: {report['range_keys_unreduced']}), max error "
              f"{report['max_error_deg']:.3f} deg / {report['max_error_cm']:.3f} cm against the unreduced edit; "
              f"pose {deg[inside].max():.3f} deg / {cm[inside].max():.3f} cm; "
              f"action {report['keys']} keys on {report['curves']} curves (source "
              f"{sum(len(f.keyframe_points) for f in src.values())} on {len(src)})")


def test_tolerance_sets_how_close_the_keys_follow(empty_blend):
    obj, rig, source = _hand_keyed_rig(empty_blend)
    clip = read_action(obj, source)
    counts = {}
    for tol in (0.1, 2.0):
        edited = _edited_result(clip, (40, 90), key_tolerance_deg=tol, key_tolerance_cm=tol)
        new = write_edited_action(obj, source, edited)
        report = new["motionrefit"]["keys"].to_dict()
        deg, cm = _pose_errors(obj, new, edited)
        assert deg.max() <= tol + 1e-3 and cm.max() <= tol + 1e-3
        assert new["motionrefit"]["settings"]["key_tolerance_deg"] == pytest.approx(tol)
        counts[tol] = report["range_keys"]
    assert counts[0.1] > 1.5 * counts[2.0]
    # 0: a key on every frame of the range
    edited = _edited_result(clip, (40, 90), key_tolerance_deg=0.0, key_tolerance_cm=0.0)
    report = write_edited_action(obj, source, edited)["motionrefit"]["keys"].to_dict()
    assert report["range_keys"] >= 0.95 * report["range_keys_unreduced"]


def test_whole_action_edit_and_euler_branch(empty_blend):
    obj, rig, source = _hand_keyed_rig(empty_blend)
    clip = read_action(obj, source)
    edited = _edited_result(clip, None)
    new = write_edited_action(obj, source, edited)
    deg, cm = _pose_errors(obj, new, edited)
    assert deg.max() <= 0.5 + 1e-3 and cm.max() <= 0.5 + 1e-3
    elbow = compat.bone_data_path(rig.bone_names["left_elbow"], "rotation_euler")
    got, src = _curves(new, obj), _curves(source, obj)
    x = got[(elbow, 0)]
    values = np.array([k.co[1] for k in x.keyframe_points])
    assert values.min() > np.pi                                  # on the source's branch, past a full turn
    assert len(x.keyframe_points) < clip.num_frames / 3
    for key in src:                                              # the bones the edit left alone: copied
        if '"spine1"' in key[0] or '"right_knee"' in key[0] or key[0] == '["energy"]':
            assert _keys(got[key]) == _keys(src[key])


def test_a_changed_curve_with_a_modifier_is_rekeyed_with_it_baked_in(empty_blend):
    obj, rig, source = _hand_keyed_rig(empty_blend)
    shoulder = compat.bone_data_path(rig.bone_names["left_shoulder"], "rotation_quaternion")
    for fc in compat.action_fcurves(source, obj):
        if fc.data_path == shoulder:
            fc.modifiers.new("NOISE").strength = 0.02
    clip = read_action(obj, source)
    edited = _edited_result(clip, (40, 90))
    new = write_edited_action(obj, source, edited)
    got = _curves(new, obj)
    assert all(len(got[(shoulder, c)].modifiers) == 0 for c in range(4))
    deg, cm = _pose_errors(obj, new, edited)          # outside too: within the tolerance (the noise is baked)
    assert deg.max() <= 0.5 + 1e-3 and cm.max() <= 0.5 + 1e-3
