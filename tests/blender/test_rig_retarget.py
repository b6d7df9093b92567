"""Real rigs through the rig maps and the retargeting, in real Blender:

* a Bandai capture imported with Blender's own BVH importer (``import_anim.bvh``),
* the same armature with Mixamo (``mixamorig:``) and Unreal-mannequin bone names,
* the Mixamo one after a round trip through Blender's own FBX exporter and importer
  (``io_scene_fbx``, Automatic Bone Orientation: bone rolls no longer world-aligned).

For each: the clip read from the rig sits on the SMPL-X version of the same motion (the BVH read by
the bpy-free core), a no-edit round trip gives the source back (per bone < 1 degree, per joint
< 1 cm; in fact the F-curves are copied), and an edit made by the engine on the rig reproduces
the engine's edit of the SMPL-X version within 2 cm per joint, with the bones the edit did not
touch (``joint_Root``) keeping their source keys.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender import compat  # noqa: E402
from motionrefit_addon.blender.rig_retarget import (detect_humanoid, read_rig_action, rig_motion,  # noqa: E402
                                                    write_rig_action)
from motionrefit_addon.core.engine import edit, get_editor  # noqa: E402
from motionrefit_addon.core.fk import joint_positions, keypoints  # noqa: E402
from motionrefit_addon.core.skeleton import JOINT_INDEX  # noqa: E402
from motionrefit_addon.io.humanoid_bvh import load_humanoid_bvh  # noqa: E402

pytestmark = pytest.mark.blender

MIXAMO = {"Hips": "Hips", "Spine": "Spine", "Chest": "Spine2", "Neck": "Neck",
          "Head": "Head"}
UNREAL = {"joint_Root": "root", "Hips": "pelvis", "Spine": "spine_01", "Chest": "spine_03", "Neck": "neck_01",
          "Head": "head"}
for _side, _mix, _ue in (("L", "Left", "l"), ("R", "Right", "r")):
    for _b, _m, _u in (("Shoulder", "Shoulder", "clavicle"), ("UpperArm", "Arm", "upperarm"),
                       ("LowerArm", "ForeArm", "lowerarm"), ("Hand", "Hand", "hand"), ("UpperLeg", "UpLeg", "thigh"),
                       ("LowerLeg", "Leg", "calf"), ("Foot", "Foot", "foot"), ("Toes", "ToeBase", "ball")):
        MIXAMO[f"{_b}_{_side}"] = f"{_mix}{_m}"
        UNREAL[f"{_b}_{_side}"] = f"{_u}_{_ue}"
RIGS = {  # rig -> (bone names, prefix, family)
    "bandai_bvh": (None, "", "bandai"),
    "mixamo": (MIXAMO, "mixamorig:", "mixamo"),
    "unreal": (UNREAL, "", "unreal"),
    "mixamo_fbx": (MIXAMO, "mixamorig:", "mixamo"),
}


@pytest.fixture(scope="module")
def walk_bvh(bandai_bvh) -> Path:
    hits = [p for p in bandai_bvh if p.stem.startswith("dataset-1_walk_normal_")]
    if not hits:
        pytest.skip("no Bandai walk take")
    return hits[0]


def renamed_bvh(src: Path, dst: Path, names: dict | None, prefix: str) -> Path:
    text = src.read_text()
    if names is not None:
        text = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)\s*$", lambda m: m.group(1) + (prefix + names[m.group(2)]
                                                                       if m.group(2) in names else m.group(2)),
                      text, flags=re.M)
    dst.write_text(text)
    return dst


def skinned_mesh(obj):
    """A small mesh skinned to every bone of ``obj`` (a character: FBX then stores a bind pose)."""
    heads = [tuple(b.head_local) for b in obj.data.bones]
    tails = [tuple(b.tail_local) for b in obj.data.bones]
    verts = heads + tails
    n = len(heads)
    mesh = bpy.data.meshes.new("body")
    mesh.from_pydata(verts, [(i, i + n) for i in range(n)], [])
    skin = bpy.data.objects.new("body", mesh)
    bpy.context.scene.collection.objects.link(skin)
    skin.parent = obj
    skin.modifiers.new("Armature", "ARMATURE").object = obj
    for i, b in enumerate(obj.data.bones):
        skin.vertex_groups.new(name=b.name).add([i, i + n], 1.0, "REPLACE")
    return skin


def make_rig(kind: str, walk: Path, tmp_path: Path):
    """The armature object for ``kind`` (see RIGS), in the current (empty) file."""
    names, prefix, _ = RIGS[kind]
    bpy.ops.import_anim.bvh(filepath=str(walk), global_scale=0.01, update_scene_fps=True,
                            update_scene_duration=True)
    obj = bpy.context.active_object
    if names is not None:  # rename in Blender: the action's F-curves follow
        for old, new in names.items():
            obj.data.bones[old].name = prefix + new
    if kind.startswith("mixamo"):  # Mixamo has no bone above the hips: drop the (still) joint_Root
        bpy.ops.object.mode_set(mode="EDIT")
        bones = obj.data.edit_bones
        bones[prefix + "Hips"].parent = None
        bones.remove(bones["joint_Root"])
        head = bones[prefix + "Head"]
        top = bones.new(prefix + "HeadTop_End")  # an unmapped bone with its own animation
        top.head, top.tail, top.parent = head.tail, head.tail + (head.tail - head.head), head
        bpy.ops.object.mode_set(mode="OBJECT")
        pb = obj.pose.bones[prefix + "HeadTop_End"]
        pb.rotation_mode = "XYZ"
        for f, angle in ((1, 0.0), (60, 0.4), (120, -0.3), (195, 0.1)):
            pb.rotation_euler = (angle, 0.0, 0.5 * angle)
            pb.keyframe_insert("rotation_euler", frame=f)
    if kind == "mixamo_fbx":
        path = tmp_path / "mixamo.fbx"
        scene = bpy.context.scene  # bake exactly the action's frames at exactly 30 fps
        scene.frame_start, scene.frame_end = (int(v) for v in compat.assigned_action(obj).frame_range)
        scene.render.fps_base = 1.0
        skin = skinned_mesh(obj)
        bpy.ops.object.select_all(action="DESELECT")
        obj.select_set(True)
        skin.select_set(True)
        bpy.context.view_layer.objects.active = obj
        bpy.ops.export_scene.fbx(filepath=str(path), use_selection=True, add_leaf_bones=False, bake_anim=True,
                                 bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False,
                                 bake_anim_simplify_factor=0.0)
        bpy.ops.wm.read_homefile(use_empty=True)
        bpy.ops.import_scene.fbx(filepath=str(path), automatic_bone_orientation=True)
        bpy.context.scene.render.fps, bpy.context.scene.render.fps_base = 30, 1.0  # the take's rate
        obj = next(o for o in bpy.data.objects if o.type == "ARMATURE")
        bone = obj.data.bones[prefix + "LeftArm"]
        assert abs(np.array(bone.matrix_local)[:3, :3] - np.eye(3)).max() > 0.5  # rolls not world-aligned
    return obj


def smplx_version(kind: str, walk: Path, tmp_path: Path):
    """The same motion read by the bpy-free core from a BVH with the rig's bone names."""
    names, prefix, _ = RIGS[kind]
    path = renamed_bvh(walk, tmp_path / f"{kind}.bvh", names, prefix)
    return load_humanoid_bvh(path, generic=True)[0]


def evaluated_joints(obj, state, frames) -> np.ndarray:
    """``(F, 22, 3)`` Blender's evaluated bone heads of the mapped body joints (model space, metres);
    spine2 (absent on Bandai-like rigs) half-way between spine1 and spine3."""
    m = state.motion
    joints = [j for j in state.match.bones if JOINT_INDEX[j] < 22]
    out = np.full((len(frames), 22, 3), np.nan)
    scene = bpy.context.scene
    for k, f in enumerate(frames):
        scene.frame_set(int(f))
        for j in joints:
            head = np.array(obj.pose.bones[state.match.bones[j]].head)
            out[k, JOINT_INDEX[j]] = m.origin + m.scale * (m.to_model @ head)
    if "spine2" not in state.match.bones:
        out[:, JOINT_INDEX["spine2"]] = 0.5 * (out[:, JOINT_INDEX["spine1"]] + out[:, JOINT_INDEX["spine3"]])
    return out


def rigid_align(a: np.ndarray, b: np.ndarray):
    """``(R, t)`` with ``b ~ a @ R.T + t`` (least squares over all points)."""
    pa, pb = a.reshape(-1, 3), b.reshape(-1, 3)
    ca, cb = pa.mean(0), pb.mean(0)
    u, _, vt = np.linalg.svd((pa - ca).T @ (pb - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return R, cb - ca @ R.T


def bone_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per frame and bone, the angle between two ``(F, B, 3, 3)`` rotation sets."""
    rel = np.swapaxes(a, -1, -2) @ b
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@pytest.mark.parametrize("kind", list(RIGS))
def test_real_rig_is_detected(kind, walk_bvh, tmp_path):
    obj = make_rig(kind, walk_bvh, tmp_path)
    match = detect_humanoid(obj)
    _, prefix, family = RIGS[kind]
    assert match.complete and match.family == family and match.prefix == prefix, match.report()


@pytest.mark.parametrize("kind", list(RIGS))
def test_no_edit_round_trip_gives_the_source_back(kind, walk_bvh, tmp_path):
    obj = make_rig(kind, walk_bvh, tmp_path)
    source = compat.assigned_action(obj)
    clip, state = read_rig_action(obj)
    # the clip is the SMPL-X version of the same motion (up to where the rig was placed)
    ref = smplx_version(kind, walk_bvh, tmp_path)
    a, b = keypoints(ref)[:, :22], keypoints(clip)[:, :22]
    R, t = rigid_align(a, b)
    assert np.abs(a @ R.T + t - b).max() < 0.01
    frames = clip.frame_numbers
    before = evaluated_joints(obj, state, frames)
    assert np.abs(before - joint_positions(clip)[:, :22]).max() < 0.01
    action = write_rig_action(obj, state, clip, "round trip")
    assert compat.assigned_action(obj) is action and source.name in bpy.data.actions
    after = evaluated_joints(obj, state, frames)
    assert np.abs(after - before).max() < 0.01
    back = rig_motion(obj, state.match, action, (int(frames[0]), int(frames[-1])))
    assert bone_angles_deg(back.basis_rot, state.motion.basis_rot).max() < 1.0


@pytest.mark.parametrize("kind", list(RIGS))
def test_edit_on_the_rig_reproduces_the_smplx_edit(kind, walk_bvh, tmp_path):
    obj = make_rig(kind, walk_bvh, tmp_path)
    source = compat.assigned_action(obj)
    clip, state = read_rig_action(obj)
    ref = smplx_version(kind, walk_bvh, tmp_path)
    settings = get_editor().settings(seed=3, clean_feet=False)  # the shipped model (a random one bends spine2,
    edited_rig = edit(clip, "raise the left arm", settings)       # which Bandai lacks)
    edited_ref = edit(ref.with_(start_frame=clip.start_frame), "raise the left arm", settings)
    action = write_rig_action(obj, state, edited_rig, "edited")
    got = evaluated_joints(obj, state, clip.frame_numbers)
    # the rig shows its own edit (the clip's joints) ...
    assert np.abs(got - joint_positions(edited_rig)[:, :22]).max() < 0.01
    # ... which is the SMPL-X version's edit, placed like the rig, scaled for proportions
    src_ref, src_rig = joint_positions(ref)[:, :22], joint_positions(clip)[:, :22]
    R, t = rigid_align(src_ref, src_rig)
    scale = clip.skeleton.bone_lengths[:22].sum() / ref.skeleton.bone_lengths[:22].sum()
    want = joint_positions(edited_ref)[:, :22] @ R.T + t
    moved = np.abs(joint_positions(edited_ref)[:, :22] - src_ref).max()
    assert moved > 0.02  # the edit did something
    assert np.abs(got - want).max() < 0.02 * max(scale, 1.0)
    # bones the edit did not touch keep their source keys (the root above the hips)
    root = {"bandai_bvh": "joint_Root", "unreal": "root"}.get(kind, "mixamorig:HeadTop_End")
    src_curves = {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(source, obj)}
    checked = 0
    for fc in compat.action_fcurves(action, obj):
        if fc.data_path.startswith(f'pose.bones["{root}"]'):
            checked += 1
            old = src_curves[(fc.data_path, fc.array_index)]
            n = len(old.keyframe_points)
            a, b = np.empty(2 * n, np.float32), np.empty(2 * len(fc.keyframe_points), np.float32)
            old.keyframe_points.foreach_get("co", a)
            fc.keyframe_points.foreach_get("co", b)
            assert np.array_equal(a, b)
    assert checked >= 3


def test_cli_edits_a_mixamo_blend_on_its_own_bones(walk_bvh, tmp_path, capsys):
    """``edit shot.blend`` finds the Mixamo armature (no SMPL-X one in the file) and keys the edit
    onto its own bones; frames outside ``--frames`` and the unmapped bone keep their source keys."""
    from motionrefit_addon.cli import run

    obj = make_rig("mixamo", walk_bvh, tmp_path)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    source_name = compat.assigned_action(obj).name
    tiny = Path(__file__).resolve().parents[1] / "engine" / "data" / "tiny_weights"
    rc = run(["edit", tmp_path / "shot.blend", "-i", "raise the left arm", "-o", tmp_path / "out.blend",
              "--weights", tiny, "--steps", "1", "--frames", "60:140", "-q"])
    assert rc == 0, capsys.readouterr().err
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out.blend"))
    obj = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    edited, source = compat.assigned_action(obj), bpy.data.actions[source_name]
    assert edited is not source and edited.name.startswith(source_name)
    clip, state = read_rig_action(obj, source)
    new = rig_motion(obj, state.match, edited, (int(clip.frame_numbers[0]), int(clip.frame_numbers[-1])))
    angles = bone_angles_deg(new.basis_rot, state.motion.basis_rot)  # (F, B)
    outside = (clip.frame_numbers < 60) | (clip.frame_numbers > 140)
    assert angles[outside].max() < 1e-3 and angles[~outside].max() > 1.0
    top = state.motion.index("mixamorig:HeadTop_End")
    assert angles[:, top].max() < 1e-4  # copied key for key (arccos noise)


def test_cli_variations_on_a_mixamo_blend_are_its_single_edits(walk_bvh, tmp_path, capsys):
    """``--variations 2`` on a non-SMPL-X rig: two actions on its own bones, each the single edit with its seed."""
    from motionrefit_addon.cli import run

    obj = make_rig("mixamo", walk_bvh, tmp_path)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    source_name = compat.assigned_action(obj).name
    tiny = Path(__file__).resolve().parents[1] / "engine" / "data" / "tiny_weights"
    common = ["-i", "raise the left arm", "--weights", tiny, "--steps", "1", "-q"]
    assert run(["edit", tmp_path / "shot.blend", "-o", tmp_path / "var.blend", "--seed", "2", "--variations", "2",
                *common]) == 0, capsys.readouterr().err
    assert run(["edit", tmp_path / "shot.blend", "-o", tmp_path / "one.blend", "--seed", "3", *common]) == 0

    def motions(path, names):
        bpy.ops.wm.open_mainfile(filepath=str(path))
        rig = next(o for o in bpy.data.objects if o.type == "ARMATURE")
        clip, state = read_rig_action(rig, bpy.data.actions[source_name])
        span = (int(clip.frame_numbers[0]), int(clip.frame_numbers[-1]))
        return [rig_motion(rig, state.match, bpy.data.actions[n], span).basis_rot for n in names], state
    base = f"{source_name} | raise the left arm"
    (v1, v2), state = motions(tmp_path / "var.blend", [f"{base} (v1)", f"{base} (v2)"])
    (single,), _ = motions(tmp_path / "one.blend", [base])
    assert bone_angles_deg(v2, single).max() < 1e-2           # variation 2 = the seed-3 edit
    assert bone_angles_deg(v1, v2).max() > 1.0                # the two variations differ
    assert bone_angles_deg(v1, state.motion.basis_rot).max() > 1.0


@pytest.fixture(scope="module")
def rigify_file(tmp_path_factory) -> Path:
    """A human rig generated by the Rigify add-on shipped in the bpy wheel, saved once per module."""
    import addon_utils
    assert "rigify" in {m.__name__ for m in addon_utils.modules()}, "the bpy wheel ships Rigify"
    bpy.ops.wm.read_homefile(use_empty=True)
    addon_utils.enable("rigify", default_set=True)
    bpy.ops.object.armature_human_metarig_add()
    bpy.ops.pose.rigify_generate()
    path = tmp_path_factory.mktemp("rigify") / "rigify.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    yield path
    # Rigify's load_post handler (its 5.0 action-slot versioning) prints a traceback for every later file the
    # process loads that is not Rigify's; disabling the add-on does not always unregister it, so remove it too
    addon_utils.disable("rigify", default_set=True)
    for handler in list(bpy.app.handlers.load_post):
        if "rigify" in (getattr(handler, "__module__", "") or ""):
            bpy.app.handlers.load_post.remove(handler)


def key_rigify_fk_motion(rig, frames=(1, 24, 48), seed=5):
    """A source motion keyed the way animators key Rigify in FK: the FK controls, torso and chest,
    neck, head and shoulders (limbs switched to FK), plus a finger control the edit must leave alone."""
    rng = np.random.default_rng(seed)
    for side in ("L", "R"):
        for limb in ("upper_arm", "thigh"):
            rig.pose.bones[f"{limb}_parent.{side}"]["IK_FK"] = 1.0
    controls = [f"{b}_fk.{s}" for b in ("upper_arm", "forearm", "hand", "thigh", "shin", "foot") for s in "LR"]
    controls += ["torso", "chest", "neck", "head", "shoulder.L", "shoulder.R", "f_index.01.L"]
    for f in frames:
        for name in controls:
            pb = rig.pose.bones[name]
            pb.rotation_mode = "QUATERNION"
            pb.rotation_quaternion = (1.0, *rng.uniform(-0.25, 0.25, 3))
            pb.keyframe_insert("rotation_quaternion", frame=f)
        rig.pose.bones["torso"].location = tuple(rng.uniform(-0.2, 0.2, 3))
        rig.pose.bones["torso"].keyframe_insert("location", frame=f)


def world_rotations(obj, bones, frames) -> np.ndarray:
    scene = bpy.context.scene
    out = np.empty((len(frames), len(bones), 3, 3))
    for k, f in enumerate(frames):
        scene.frame_set(int(f))
        for i, b in enumerate(bones):
            out[k, i] = np.array(obj.pose.bones[b].matrix)[:3, :3]
    return out


def test_rigify_rig_round_trip_and_edit_on_its_fk_controls(rigify_file):
    """Detection picks the ORG- bones (the final pose); the pose is read from Blender's evaluation
    (A-pose rest, rolled bones, spine.005 folded in); writing goes onto the FK controls with the
    limbs switched to FK: no edit gives the source pose back, an engine edit is reproduced."""
    from motionrefit_addon.blender.rig_retarget import write_rigify_fk_action

    bpy.ops.wm.open_mainfile(filepath=str(rigify_file))
    rig = bpy.data.objects["rig"]
    match = detect_humanoid(rig)
    assert match.complete and match.family == "rigify" and match.prefix == "ORG-", match.report()
    assert match.bones["neck"] == "ORG-spine.004" and match.bones["head"] == "ORG-spine.006"
    key_rigify_fk_motion(rig)
    source = compat.assigned_action(rig)
    clip, state = read_rig_action(rig)  # ORG bones have constraints: Blender's evaluated pose is read
    assert clip.num_frames == 48
    frames = clip.frame_numbers
    src = evaluated_joints(rig, state, frames)
    assert np.abs(src - joint_positions(clip)[:, :22]).max() < 0.01
    # the skeleton is the rig's own size, in the SMPL-X T-pose (arms along +-x although the rest is an A-pose)
    arm = clip.skeleton.offsets[JOINT_INDEX["left_elbow"]]
    assert arm[0] > 0.2 and abs(arm[1]) < 1e-9
    org = [match.bones[j] for j in match.bones if JOINT_INDEX[j] < 22]
    src_rot = world_rotations(rig, org, frames)

    write_rigify_fk_action(rig, state, clip, "round trip", source_action=source)
    assert np.abs(evaluated_joints(rig, state, frames) - src).max() < 0.01
    assert bone_angles_deg(world_rotations(rig, org, frames), src_rot).max() < 1.0

    edited = edit(clip, "raise the left arm", get_editor().settings(seed=3, clean_feet=False))
    action = write_rigify_fk_action(rig, state, edited, "edited", source_action=source)
    got = evaluated_joints(rig, state, frames)
    assert np.abs(joint_positions(edited)[:, :22] - joint_positions(clip)[:, :22]).max() > 0.02
    err = np.abs(got - joint_positions(edited)[:, :22]).max(axis=(0, 2))
    # Every body joint within 1 mm (< 0.01 mm measured; 4.2 cm above the waist before the chest's FK control
    # and the lower spine's tweaks were written from the clip's joint positions)
    assert err.max() < 1e-3
    curves = {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(action, rig)}
    assert curves[('pose.bones["upper_arm_parent.L"]["IK_FK"]', 0)].evaluate(10) == 1.0
    finger = [fc for fc in compat.action_fcurves(source, rig) if '"f_index.01.L"' in fc.data_path]
    assert finger
    for fc in finger:  # a bone the edit does not drive keeps its source keys
        new = curves[(fc.data_path, fc.array_index)]
        assert [tuple(k.co) for k in new.keyframe_points] == [tuple(k.co) for k in fc.keyframe_points]


def test_rigify_spine_bend_is_met_exactly(rigify_file):
    """A lower-spine bend the torso-chest interpolation cannot make (spine1 and spine2 each 20 degrees
    forward): the chest's FK control carries the chest to where the clip puts it, the tweaks bend
    ORG-spine.001/.002, and the whole upper body follows (4-16 cm off when only torso and chest were keyed)."""
    from motionrefit_addon.blender.rig_retarget import write_rigify_fk_action
    from motionrefit_addon.core import quaternion as Q

    bpy.ops.wm.open_mainfile(filepath=str(rigify_file))
    rig = bpy.data.objects["rig"]
    key_rigify_fk_motion(rig)
    clip, state = read_rig_action(rig)
    rot = clip.rotations.copy()
    for j in ("spine1", "spine2"):
        rot[:, JOINT_INDEX[j]] = Q.multiply(Q.from_axis_angle(np.array([0.35, 0.0, 0.1])), rot[:, JOINT_INDEX[j]])
    bent = clip.with_(rotations=rot)
    action = write_rigify_fk_action(rig, state, bent, "bent")
    got = evaluated_joints(rig, state, clip.frame_numbers)
    assert np.abs(joint_positions(bent)[:, :22] - joint_positions(clip)[:, :22]).max() > 0.1
    assert np.abs(got - joint_positions(bent)[:, :22]).max() < 1e-3
    paths = {fc.data_path for fc in compat.action_fcurves(action, rig)}
    assert {'pose.bones["spine_fk.003"].location', 'pose.bones["tweak_spine.001"].rotation_euler',
            'pose.bones["tweak_spine.002"].location'} <= paths


def test_cli_edits_a_rigify_blend_on_its_fk_controls(rigify_file, tmp_path, capsys):
    """``edit shot.blend`` on a Rigify character: the new action keys the FK controls (limbs in FK),
    the ORG bones follow it inside ``--frames`` and keep the source pose outside."""
    from motionrefit_addon.cli import run

    bpy.ops.wm.open_mainfile(filepath=str(rigify_file))
    rig = bpy.data.objects["rig"]
    key_rigify_fk_motion(rig)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "shot.blend"))
    clip, state = read_rig_action(rig)
    before = evaluated_joints(rig, state, clip.frame_numbers)
    tiny = Path(__file__).resolve().parents[1] / "engine" / "data" / "tiny_weights"
    rc = run(["edit", tmp_path / "shot.blend", "-i", "raise the left arm", "-o", tmp_path / "out.blend",
              "--weights", tiny, "--steps", "1", "--frames", "12:36", "-q"])
    assert rc == 0, capsys.readouterr().err
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out.blend"))
    rig = bpy.data.objects["rig"]
    paths = {fc.data_path for fc in compat.action_fcurves(compat.assigned_action(rig), rig)}
    # the limbs were in FK already (IK_FK = 1, unkeyed): the switches need no keys (edit_keys)
    assert 'pose.bones["upper_arm_parent.L"]["IK_FK"]' not in paths and rig.pose.bones["upper_arm_parent.L"]["IK_FK"] == 1
    assert 'pose.bones["hand_fk.L"].rotation_quaternion' in paths
    assert not any(p.startswith('pose.bones["ORG-') for p in paths)
    after = evaluated_joints(rig, state, clip.frame_numbers)
    outside = (clip.frame_numbers < 12) | (clip.frame_numbers > 36)
    assert np.abs(after[outside] - before[outside]).max() < 0.01
    assert np.abs(after[~outside] - before[~outside]).max() > 0.01
