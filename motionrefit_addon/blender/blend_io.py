""".blend files for the command line (``motionrefit_addon.cli``): open, pick the armature and
action, build a file around the neutral rig, save atomically. (The edited action itself is written by
:func:`.edited_action.write_edited_action`, the same writer the panel uses.)

Runs wherever ``bpy`` runs: the PyPI ``bpy`` module (``python -m motionrefit_addon``) or Blender
itself (``blender -b --command motionrefit``). Only :mod:`motionrefit_addon.cli` uses it.
"""
from __future__ import annotations

import os
from pathlib import Path

import bpy

from ..core.atomic import temp_path
from ..core.clip import Clip
from .action_io import read_action, write_action
from .neutral_rig import create_neutral_rig
from .rig import is_smplx_armature


class BlendInputError(ValueError):
    """The .blend file has no (unique) SMPL-X armature or action matching the request."""


#: How a .blend file starts: uncompressed, gzip (Blender < 3.0) or zstd (3.0+) compressed.
BLEND_MAGICS = (b"BLENDER", b"\x1f\x8b", b"\x28\xb5\x2f\xfd")


def blend_block_problem(path: str | os.PathLike) -> str | None:
    """Walk the file-block headers of an uncompressed .blend (without bpy) and say what is wrong:
    a block whose length runs past the end of the file, a negative length, no closing ``ENDB``
    block (a truncated file). Blender reports all of these as "Missing DNA block" (after trying to
    allocate the bogus length: "Malloc returns null: len=3342580597124 in new_bhead"); this names the
    block and where the file ends. ``None`` if the chain is sound, or for compressed files and header
    formats this check does not know (Blender then reports on its own)."""
    import struct

    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(17)
        if not head.startswith(b"BLENDER"):
            return None  # compressed (gzip/zstd): Blender decompresses and checks
        if head[7:12] == b"17-01":        # Blender 5.0+ header: BLENDER17-01v0500, 64-bit block lengths
            pos, little = 17, head[12:13] == b"v"
            fmt, bhead = ("<" if little else ">") + "4siQqq", 32
            length_of = lambda f: f[3]  # noqa: E731
        elif head[7:8] in (b"_", b"-") and head[8:9] in (b"v", b"V"):   # BLENDER-v402 / BLENDER_v279
            pos, little, ptr = 12, head[8:9] == b"v", 8 if head[7:8] == b"-" else 4
            fmt, bhead = ("<" if little else ">") + "4si" + ("Q" if ptr == 8 else "I") + "ii", 16 + ptr
            length_of = lambda f: f[1]  # noqa: E731
        else:
            return None
        blocks = 0
        while True:
            fh.seek(pos)
            raw = fh.read(bhead)
            if len(raw) < bhead:
                return f"it ends at byte {size:,} inside or before block {blocks + 1}'s header, with no end block"
            fields = struct.unpack(fmt, raw)
            code, length = fields[0], length_of(fields)
            if code == b"ENDB":
                return None
            if length < 0 or pos + bhead + length > size:
                return (f"block {blocks + 1} ({code!r} at byte {pos:,}) says it holds {length:,} bytes, but the file "
                        f"ends at byte {size:,}")
            pos += bhead + length
            blocks += 1


def open_blend(path: str | os.PathLike) -> None:
    """Load ``path`` as the current file (``FileNotFoundError`` if it is not there; a file that is
    not a .blend, or that Blender cannot read -- truncated, damaged -- raises :class:`BlendInputError`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such .blend file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        raise BlendInputError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    if not head.startswith(BLEND_MAGICS):
        raise BlendInputError(f"{path}: not a .blend file (it does not start with Blender's file header); "
                              "open the right file, or re-save it from Blender")
    problem = blend_block_problem(path)
    if problem:
        raise BlendInputError(f"{path}: this .blend is truncated or damaged ({problem}): restore it from a backup "
                              "(Blender keeps NAME.blend1 next to it) or save it again from where it came from")
    try:
        bpy.ops.wm.open_mainfile(filepath=str(path.resolve()), load_ui=False)
    except RuntimeError as exc:
        lines = [" ".join(line.split()) for line in str(exc).splitlines() if line.strip()]
        detail = "; ".join(lines)[:200] or "unknown reason"
        raise BlendInputError(f"{path}: Blender cannot open this .blend ({detail}); it is probably truncated or "
                              "damaged: restore it from a backup (Blender keeps NAME.blend1 next to it)") from None


def new_empty_file(fps: float | None = None) -> None:
    """Start an empty file; set the scene frame rate to ``fps`` (integer rate + fps_base)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    if fps is not None:
        scene = bpy.context.scene
        rate = max(1, int(round(fps)))
        scene.render.fps = rate
        scene.render.fps_base = rate / float(fps)


def smplx_armatures() -> list:
    return sorted((o for o in bpy.data.objects if o.type == "ARMATURE" and is_smplx_armature(o)),
                  key=lambda o: o.name)


def humanoid_armatures(rig_map=None) -> list:
    """Armatures that are not SMPL-X but can be edited through the rig maps (Mixamo, Unreal, ...;
    :func:`.rig_support.rig_support`, with ``rig_map`` if given)."""
    from .rig_support import rig_support
    found = sorted((o for o in bpy.data.objects if o.type == "ARMATURE"
                    and rig_support(o, rig_map).kind == "humanoid"), key=lambda o: o.name)
    animated = [o for o in found if o.animation_data is not None and o.animation_data.action is not None]
    return animated or found  # e.g. a Rigify rig and its (unanimated) meta-rig: the rig


def pick_armature(object_name: str | None = None, rig_map=None):
    """The armature named ``object_name``, else the file's only SMPL-X armature, else its only other
    humanoid armature (recognised through the rig maps; ``rig_map``: a family name or preset file
    instead of detection plus the mapping stored on the armature)."""
    from .rig_support import rig_support
    if object_name:
        obj = bpy.data.objects.get(object_name)
        if obj is None:
            names = ", ".join(o.name for o in bpy.data.objects if o.type == "ARMATURE") or "none"
            raise BlendInputError(f"no object named {object_name!r} in the file (armatures: {names})")
        if obj.type != "ARMATURE":
            obj = obj.parent if obj.parent is not None and obj.parent.type == "ARMATURE" else obj
        support = rig_support(obj, rig_map)
        if not support.supported:
            raise BlendInputError(f"{object_name!r} cannot be edited: {support.reason} (it is neither an SMPL-X "
                                  "armature nor a humanoid rig the rig maps recognise; set the missing joints in the "
                                  "Rig Mapping panel, or pass --rig-map FILE)"
                                  + (":\n" + support.detail if support.detail else ""))
        return obj
    found = smplx_armatures() if rig_map in (None, "auto") else []
    if not found:
        found = humanoid_armatures(rig_map)
        if len(found) > 1:
            raise BlendInputError("the file has no SMPL-X armature but several humanoid ones ("
                                  + ", ".join(o.name for o in found) + "): choose one with --object NAME")
    if not found:
        why = "; ".join(f"{o.name}: {rig_support(o, rig_map).reason}" for o in bpy.data.objects
                        if o.type == "ARMATURE")
        raise BlendInputError("the file has no SMPL-X armature (an armature with the SMPL-X bone names: "
                              "pelvis, left_hip, ..., right_wrist) and no other humanoid armature the rig maps "
                              "recognise (Mixamo, Rigify, Unreal, Auto-Rig Pro deform bones, BVH imports; see "
                              "motionrefit_addon/rigmaps/)" + (f" ({why})" if why else "")
                              + "; map its joints in the Rig Mapping panel or pass --rig-map FILE, create an SMPL-X "
                              "rig with the SMPL-X add-on or `python -m motionrefit_addon import-bvh`")
    if len(found) > 1:
        raise BlendInputError("the file has several SMPL-X armatures (" + ", ".join(o.name for o in found)
                              + "): choose one with --object NAME")
    return found[0]


def pick_action(obj, action_name: str | None = None):
    """The action named ``action_name``, else the one assigned to ``obj``."""
    if action_name:
        action = bpy.data.actions.get(action_name)
        if action is None:
            names = ", ".join(a.name for a in bpy.data.actions) or "none"
            raise BlendInputError(f"no action named {action_name!r} in the file (actions: {names})")
        return action
    ad = obj.animation_data
    action = ad.action if ad is not None else None
    if action is None:
        names = ", ".join(a.name for a in bpy.data.actions) or "none"
        raise BlendInputError(f"armature {obj.name!r} has no action assigned: choose one with --action NAME "
                              f"(actions in the file: {names})")
    return action


def read_blend_clip(object_name: str | None = None, action_name: str | None = None, rig_map=None):
    """``(obj, action, Clip)`` from the current file (``rig_map``: see :func:`pick_armature`)."""
    from .rig_support import rig_support
    obj = pick_armature(object_name, rig_map)
    action = pick_action(obj, action_name)
    support = rig_support(obj, rig_map).require(f"Armature '{obj.name}'")
    if support.match is None:
        return obj, action, read_action(obj, action)
    from .rig_retarget import read_rig_action
    return obj, action, read_rig_action(obj, action, match=support.match)[0]


def build_rig_file(source: Clip, source_name: str, rig_name: str = "SMPLX-neutral"):
    """A new empty file holding a neutral-style rig on ``source.skeleton`` with ``source`` keyed
    as the action ``source_name``; returns ``(obj, action)``."""
    new_empty_file(source.fps)
    scene = bpy.context.scene
    obj = create_neutral_rig(scene, name=rig_name, skeleton=source.skeleton)
    action = write_action(obj, source, source_name)
    action.use_fake_user = True
    scene.frame_start = int(source.start_frame)
    scene.frame_end = int(source.start_frame + source.num_frames - 1)
    return obj, action


def save_blend_atomic(path: str | os.PathLike) -> Path:
    """Save the current file as a copy at ``path``: written to a temporary file in the same folder,
    then moved into place (``os.replace``), so a failure leaves no partial file."""
    path = Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)  # also removes what killed saves left in this folder
    try:
        result = bpy.ops.wm.save_as_mainfile(filepath=str(tmp), copy=True, check_existing=False, compress=False)
        if "FINISHED" not in result or not tmp.is_file():
            raise OSError(f"Blender could not save {path}")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
        for extra in (tmp.with_name(tmp.name + "1"), tmp.with_name(tmp.name + "@")):
            if extra.exists():
                extra.unlink()
    return path
