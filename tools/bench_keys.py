"""Key reduction benchmark: the add-on's reducer (``core.keys``) against Blender's own ``graph.decimate``.

``python tools/bench_keys.py [--weights DIR]`` (needs ``bpy``). The demo walk (4 s, 30 fps, keyed on every
frame like ``make demo``) is edited with the shipped weights ("raise the left arm higher"), once over the
whole action and once over frames 40-90, and each result is written three ways:

* ``unreduced``: a key on every frame of the range on every changed channel (tolerance 0);
* ``reducer``: the add-on's writer at the default tolerance (0.5 degrees, 0.5 cm);
* ``decimate``: the unreduced action, then Blender's ``graph.decimate`` (mode ``ERROR``) on the keys inside
  the range, with the largest error margin (found by bisection) that keeps the same bound.

For each: keys inside the range (all curves), the largest error against the unreduced edit at any frame of the
range (the bone's rotation angle in degrees, the pelvis location in cm, evaluated from the F-curves), and the
time the reduction took. The last line printed is one JSON object. A developer tool, not part of the add-on.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402


def _curves(action, obj):
    from motionrefit_addon.blender import compat
    return {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(action, obj)}


def _sample(fc, frames):
    return np.array([fc.evaluate(float(f)) for f in frames])


def _errors(obj, action, reference, channels, frames):
    """Largest rotation (degrees) and location (cm) error of ``action`` against ``reference`` (same curves)."""
    from motionrefit_addon.core.keys import channel_error
    got, ref = _curves(action, obj), _curves(reference, obj)
    deg = cm = 0.0
    for path, count, kind, cm_per_unit in channels:
        if (path, 0) not in ref:
            continue
        a = np.stack([_sample(got[(path, c)], frames) for c in range(count)], axis=1)
        b = np.stack([_sample(ref[(path, c)], frames) for c in range(count)], axis=1)
        e = float(channel_error(kind, cm_per_unit)(a, b).max())
        if kind == "location":
            cm = max(cm, e)
        else:
            deg = max(deg, e)
    return deg, cm


def _range_keys(obj, action, paths, lo, hi):
    n = 0
    for (path, _), fc in _curves(action, obj).items():
        if path in paths:
            co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
            fc.keyframe_points.foreach_get("co", co)
            n += int(((co[0::2] >= lo - 1e-4) & (co[0::2] <= hi + 1e-4)).sum())
    return n


def _decimate(obj, action, paths, lo, hi, margin):
    """Blender's decimate on a copy of ``action``: the keys inside ``lo..hi`` of the curves on ``paths``."""
    import bpy
    from motionrefit_addon.blender import compat
    copy = action.copy()
    obj.animation_data.action = copy
    if compat.HAS_SLOTTED_ACTIONS:
        obj.animation_data.action_slot = copy.slots[0]
    for fc in compat.action_fcurves(copy, obj):
        fc.select = fc.data_path in paths
        fc.hide = False
        n = len(fc.keyframe_points)
        co = np.empty(2 * n, dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        sel = (co[0::2] >= lo - 1e-4) & (co[0::2] <= hi + 1e-4) & fc.select
        for prop in ("select_control_point", "select_left_handle", "select_right_handle"):
            fc.keyframe_points.foreach_set(prop, sel)
    win = bpy.context.window_manager.windows[0]
    area = max(win.screen.areas, key=lambda a: a.width * a.height)
    area.type = "GRAPH_EDITOR"
    space = area.spaces.active
    space.dopesheet.show_only_selected = False
    region = next(r for r in area.regions if r.type == "WINDOW")
    for o in bpy.context.view_layer.objects:
        o.select_set(o == obj)
    bpy.context.view_layer.objects.active = obj
    t = time.perf_counter()
    with bpy.context.temp_override(window=win, screen=win.screen, area=area, region=region):
        bpy.ops.graph.decimate(mode="ERROR", remove_error_margin=margin)
    return copy, time.perf_counter() - t


def run_case(obj, source, edited, frames_range, label):
    import bpy
    from motionrefit_addon.blender import compat
    from motionrefit_addon.blender.edited_action import write_edited_action
    from motionrefit_addon.blender.rig import detect_rig
    from motionrefit_addon.core.settings import EditSettings

    def written(tol_deg, tol_cm):
        settings = EditSettings.from_dict(edited.meta["settings"]).replace(key_tolerance_deg=tol_deg,
                                                                           key_tolerance_cm=tol_cm)
        clip = edited.with_(meta={**edited.meta, "settings": settings.as_dict()})
        obj.animation_data.action = source
        if compat.HAS_SLOTTED_ACTIONS:
            obj.animation_data.action_slot = source.slots[0]
        from motionrefit_addon.blender import edit_keys
        spent = []
        reduce_plans = edit_keys._reduce_plans

        def timed(*a, **kw):
            t = time.perf_counter()
            reduce_plans(*a, **kw)
            spent.append(time.perf_counter() - t)

        edit_keys._reduce_plans = timed
        try:
            t = time.perf_counter()
            action = write_edited_action(obj, source, clip)
            total = time.perf_counter() - t
        finally:
            edit_keys._reduce_plans = reduce_plans
        return action, (total, sum(spent))

    lo, hi = frames_range
    full, _ = written(0.0, 0.0)
    reduced, t_reduced = written(0.5, 0.5)
    rig = detect_rig(obj)
    pose_bones = obj.pose.bones
    from motionrefit_addon.blender.action_io import _rotation_property
    channels = []
    scale = float(obj.scale[0]) * float(bpy.context.scene.unit_settings.scale_length or 1.0)
    for bone in rig.bone_names.values():
        prop, count = _rotation_property(pose_bones[bone])
        channels.append((compat.bone_data_path(bone, prop), count, pose_bones[bone].rotation_mode, 100.0))
        channels.append((compat.bone_data_path(bone, "location"), 3, "location", 100.0 * scale))
    src_curves, red_curves = _curves(source, obj), _curves(reduced, obj)

    def co(fc):
        buf = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
        fc.keyframe_points.foreach_get("co", buf)
        return buf

    keyed = {k[0] for k, fc in red_curves.items() if k not in src_curves or not np.array_equal(co(fc), co(src_curves[k]))}
    frames = np.arange(lo, hi + 1)
    out = {"case": label, "frames": [lo, hi], "keyed_channels": len(keyed),
           "unreduced_keys": _range_keys(obj, full, keyed, lo, hi),
           "source_keys": sum(len(fc.keyframe_points) for fc in src_curves.values()),
           "new_action_keys": sum(len(fc.keyframe_points) for fc in red_curves.values())}
    deg, cm = _errors(obj, reduced, full, channels, frames)
    out["reducer"] = {"keys": _range_keys(obj, reduced, keyed, lo, hi), "max_deg": round(deg, 4),
                      "max_cm": round(cm, 4), "reduce_s": round(t_reduced[1], 3), "write_s": round(t_reduced[0], 3)}
    # decimate: the largest margin that keeps 0.5 deg / 0.5 cm (bisection on a log scale)
    good, bad = 1e-6, 0.5
    best = None
    for _ in range(14):
        margin = float(np.sqrt(good * bad))
        dec, t_dec = _decimate(obj, full, keyed, lo, hi, margin)
        deg, cm = _errors(obj, dec, full, channels, frames)
        if deg <= 0.5 and cm <= 0.5:
            good = margin
            best = {"keys": _range_keys(obj, dec, keyed, lo, hi), "max_deg": round(deg, 4), "max_cm": round(cm, 4),
                    "margin": margin, "decimate_s": round(t_dec, 3)}
        else:
            bad = margin
        bpy.data.actions.remove(dec)
    out["decimate"] = best
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--weights", default=None, help="weights folder (default: the shipped weights)")
    parser.add_argument("--instruction", default="raise the left arm higher")
    args = parser.parse_args(argv)
    from motionrefit_addon.blender import blend_io
    from motionrefit_addon.core.engine import get_editor
    from motionrefit_addon.demo import walk_clip

    editor = get_editor(args.weights)
    source_clip = walk_clip(4.0, 30.0)
    results = []
    for label, frames in (("demo (whole action)", None), ("demo, Range 40-90", (40, 90))):
        obj, source = blend_io.build_rig_file(source_clip, "demo_walk")
        edited = editor.edit(source_clip, args.instruction, editor.settings(frames=frames))
        first = source_clip.start_frame
        rng = frames or (first, first + source_clip.num_frames - 1)
        results.append(run_case(obj, source, edited, rng, label))
        print(json.dumps(results[-1]))
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
