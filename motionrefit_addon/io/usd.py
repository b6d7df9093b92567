"""UsdSkel export of :class:`~motionrefit_addon.core.clip.Clip` objects (pure ``pxr``, no bpy).

Layout of a written stage (one ``SkelRoot`` per clip under a common default prim)::

    /MotionReFit                       Xform (default prim)
    /MotionReFit/<Name>                SkelRoot
    /MotionReFit/<Name>/Skeleton       Skeleton  (joints, bindTransforms, restTransforms,
                                                 skel:animationSource -> Animation)
    /MotionReFit/<Name>/Animation      SkelAnimation (translations, rotations, scales per frame)

Conventions:

* Joint data is stored in the project's model space (Y-up, metres, SMPL-X world-aligned joint
  frames), so each joint rotation *is* the SMPL-X local rotation. With ``up_axis="Z"`` (the
  default, Blender's convention) the stage's ``upAxis`` is Z and the ``Skeleton`` prim carries
  a +90 degree X rotation (``axes.BLENDER_FROM_MODEL``) that stands the body up in Z-up world
  space; with ``up_axis="Y"`` there is no such transform. World joint positions are
  therefore ``skeleton_prim_world_transform * ComputeJointSkelTransforms``.
* Joint tokens are ancestor paths (``pelvis/spine1/spine2/...``), in SMPL-X joint order.
* ``restTransforms`` are parent-relative rest transforms (translation = the skeleton offset),
  ``bindTransforms`` skeleton-space rest transforms (translation = rest joint position).
* Time codes are the clip's own frame numbers (``clip.start_frame + i``);
  ``timeCodesPerSecond == framesPerSecond == clip.fps``; the stage's start/end time codes
  span all clips.
* ``clip.meta`` entries of plain types (str/int/float/bool) go into the SkelAnimation prim's
  ``customData`` under ``motionrefit:<key>`` (instruction, model version, ...); a dict entry (the edit's
  ``settings``) becomes a nested dictionary ``motionrefit:settings`` with its plain-typed entries and
  whole-number pairs (``frames``); ``None`` entries are left out.

``pxr`` is imported lazily: inside Blender its bundled USD is used, elsewhere ``usd-core``.
"""
from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from ..core.atomic import temp_path
from ..core.axes import BLENDER_FROM_MODEL
from ..core.clip import Clip
from ..core.skeleton import JOINT_NAMES

ROOT_PRIM = "/MotionReFit"


class UsdUnavailableError(ImportError):
    """The USD Python bindings (``pxr``) cannot be imported."""


def import_pxr():
    """Return the ``pxr`` modules ``(Usd, UsdGeom, UsdSkel, Vt, Gf, Sdf, Tf)``.

    Raises :class:`UsdUnavailableError` with a fix when ``pxr`` is missing.
    """
    try:
        from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise UsdUnavailableError(
            "USD export needs the 'pxr' USD Python bindings, which could not be imported "
            f"({exc}). Inside Blender they come with Blender's own Python; outside Blender "
            "install them with 'pip install usd-core'.") from exc
    return Usd, UsdGeom, UsdSkel, Vt, Gf, Sdf, Tf


def joint_paths(names: Sequence[str], parents: Sequence[int], make_valid=None) -> list[str]:
    """UsdSkel joint tokens: ``'/'``-joined ancestor names for every joint.

    ``names``/``parents`` are per joint, parents before children (``-1`` marks a root).
    ``make_valid`` sanitises each name (e.g. ``Tf.MakeValidIdentifier``).
    """
    fix = make_valid or (lambda s: s)
    paths: list[str] = []
    for j, p in enumerate(parents):
        if p >= j:
            raise ValueError(f"joint {j} has parent {p}: parents must come before children")
        own = fix(names[j])
        paths.append(own if p < 0 else f"{paths[p]}/{own}")
    return paths


def _prim_name(name: str, taken: set[str], make_valid) -> str:
    base = make_valid(name) if name else "Clip"
    out, k = base, 1
    while out in taken:
        k += 1
        out = f"{base}_{k}"
    taken.add(out)
    return out


def _matrices_from_translations(Gf, Vt, translations: np.ndarray):
    """``(J, 3)`` translations -> ``Vt.Matrix4dArray`` of pure translations (row-vector Gf)."""
    mats = []
    for t in translations:
        m = Gf.Matrix4d(1.0)
        m.SetTranslateOnly(Gf.Vec3d(*map(float, t)))
        mats.append(m)
    return Vt.Matrix4dArray(mats)


def write_usd_skel(clip_or_clips: Clip | Iterable[Clip], path: str | os.PathLike, *,
                   up_axis: str = "Z", names: Sequence[str] | None = None,
                   joint_names: Sequence[str] | None = None,
                   before_save: Callable[[object], None] | None = None) -> Path:
    """Write one or more clips as UsdSkel ``Skeleton`` + ``SkelAnimation`` prims.

    * ``clip_or_clips``: a :class:`Clip` or an iterable of clips; all must share one ``fps``
      (a stage has a single ``timeCodesPerSecond``).
    * ``path``: ``.usda`` (text), ``.usdc`` or ``.usd`` (binary crate). Written to a temporary
      file next to it and moved into place, so a failed export leaves no partial file.
    * ``up_axis``: ``"Z"`` (Blender) or ``"Y"`` (model space, SMPL-X / most DCCs).
    * ``names``: one prim name per clip (default: ``clip.meta["name"]`` or ``Clip``, made
      valid and unique).
    * ``joint_names``: the 55 joint names to write (default: SMPL-X names), e.g. a rig's own
      bone names.
    * ``before_save``: called with the ``Usd.Stage`` once the clips are in it, before it is saved
      (the Blender layer adds Blender's own mesh export there); an error in it leaves no file.

    Returns the written path. See the module docstring for the stage layout.
    """
    Usd, UsdGeom, UsdSkel, Vt, Gf, Sdf, Tf = import_pxr()
    clips = [clip_or_clips] if isinstance(clip_or_clips, Clip) else list(clip_or_clips)
    if not clips:
        raise ValueError("write_usd_skel needs at least one clip")
    for c in clips:
        if not isinstance(c, Clip):
            raise TypeError(f"write_usd_skel expects Clip objects, got {type(c).__name__}")
    fps_values = {c.fps for c in clips}
    if len(fps_values) != 1:
        raise ValueError(f"all clips in one USD file must share one frame rate, got {sorted(fps_values)}; "
                         "resample them (core.resample.resample_clip) or write separate files")
    fps = fps_values.pop()
    up = str(up_axis).upper()
    if up not in ("Y", "Z"):
        raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    if names is not None and len(names) != len(clips):
        raise ValueError(f"got {len(names)} names for {len(clips)} clips")
    jnames = list(joint_names) if joint_names is not None else list(JOINT_NAMES)
    if len(jnames) != len(JOINT_NAMES):
        raise ValueError(f"joint_names must list {len(JOINT_NAMES)} names, got {len(jnames)}")

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".usd", ".usda", ".usdc"):
        raise ValueError(f"USD path must end in .usd, .usda or .usdc, got {path.name!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)

    stage = Usd.Stage.CreateNew(str(tmp))
    try:
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up == "Z" else UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        stage.SetStartTimeCode(float(min(c.start_frame for c in clips)))
        stage.SetEndTimeCode(float(max(c.start_frame + c.num_frames - 1 for c in clips)))
        top = UsdGeom.Xform.Define(stage, ROOT_PRIM)
        stage.SetDefaultPrim(top.GetPrim())
        top.GetPrim().SetCustomDataByKey("motionrefit:generator", "MotionReFit for Blender")

        taken: set[str] = set()
        for i, clip in enumerate(clips):
            wanted = names[i] if names is not None else str(clip.meta.get("name") or "Clip")
            _write_clip(stage, f"{ROOT_PRIM}/{_prim_name(wanted, taken, Tf.MakeValidIdentifier)}",
                        clip, jnames, up, (Usd, UsdGeom, UsdSkel, Vt, Gf, Sdf, Tf))
        if before_save is not None:
            before_save(stage)
        stage.GetRootLayer().Save()
    except BaseException:
        del stage
        if tmp.exists():
            tmp.unlink()
        raise
    del stage
    os.replace(tmp, path)
    return path


def _write_clip(stage, prim_path: str, clip: Clip, jnames: list[str], up: str, pxr_mods) -> None:
    Usd, UsdGeom, UsdSkel, Vt, Gf, Sdf, Tf = pxr_mods
    sk = clip.skeleton
    root = UsdSkel.Root.Define(stage, prim_path)
    skel = UsdSkel.Skeleton.Define(stage, f"{prim_path}/Skeleton")
    anim = UsdSkel.Animation.Define(stage, f"{prim_path}/Animation")
    tokens = Vt.TokenArray(joint_paths(jnames, sk.parents, Tf.MakeValidIdentifier))
    skel.CreateJointsAttr(tokens)
    skel.CreateRestTransformsAttr(_matrices_from_translations(Gf, Vt, sk.offsets))
    skel.CreateBindTransformsAttr(_matrices_from_translations(Gf, Vt, sk.rest_positions()))
    if up == "Z":
        # Model space (Y-up) -> Z-up world: a +90 degree rotation about X.
        m = np.eye(4)
        m[:3, :3] = BLENDER_FROM_MODEL.T  # Gf matrices act on row vectors
        UsdGeom.Xformable(skel.GetPrim()).AddTransformOp().Set(Gf.Matrix4d(m.tolist()))
    binding = UsdSkel.BindingAPI.Apply(skel.GetPrim())
    binding.CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    UsdSkel.BindingAPI.Apply(root.GetPrim())

    anim.CreateJointsAttr(tokens)
    n_joints = len(jnames)
    anim.CreateScalesAttr().Set(Vt.Vec3hArray.FromNumpy(np.ones((n_joints, 3), dtype=np.float16)))
    rot_attr = anim.CreateRotationsAttr()
    trans_attr = anim.CreateTranslationsAttr()
    translations = np.array(sk.offsets, dtype=np.float32)
    rot_xyzw = np.ascontiguousarray(clip.rotations[:, :, [1, 2, 3, 0]], dtype=np.float32)
    roots = np.asarray(clip.root_positions, dtype=np.float32)
    for i, frame in enumerate(clip.frame_numbers):
        t = Usd.TimeCode(float(frame))
        translations[0] = roots[i]
        trans_attr.Set(Vt.Vec3fArray.FromNumpy(translations), t)
        rot_attr.Set(Vt.QuatfArray.FromNumpy(rot_xyzw[i]), t)

    prim = anim.GetPrim()
    prim.SetCustomDataByKey("motionrefit:fps", float(clip.fps))
    prim.SetCustomDataByKey("motionrefit:start_frame", int(clip.start_frame))
    for key, value in clip.meta.items():
        if isinstance(value, dict):
            for sub, item in value.items():
                _set_custom(prim, f"motionrefit:{_custom_key(key)}:{_custom_key(sub)}", item)
        else:
            _set_custom(prim, f"motionrefit:{_custom_key(key)}", value)


def _set_custom(prim, keypath: str, value) -> None:
    """One ``customData`` entry of a plain type (a ``:`` in ``keypath`` nests dictionaries)."""
    from pxr import Vt

    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, (str, bool, int, float)):
        prim.SetCustomDataByKey(keypath, value)
    elif isinstance(value, (list, tuple)) and value and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        prim.SetCustomDataByKey(keypath, Vt.IntArray(list(value)))


def _custom_key(key) -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", str(key)) or "_"
