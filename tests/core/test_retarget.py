"""Retarget in/out in the bpy-free core, on real Bandai captures (also renamed to Mixamo and
Unreal bone names): the clip sits where the rig's joints are, a round trip with no edit gives the
source back, an edit is reproduced on the rig's own bones, untouched bones keep their values."""
from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.fk import joint_positions, keypoints
from motionrefit_addon.core.retarget import clip_to_rig, world_transforms
from motionrefit_addon.core.rigmap import RigMapError
from motionrefit_addon.core.skeleton import JOINT_INDEX
from motionrefit_addon.io.bandai import bandai_keypoints, load_bandai_clip
from motionrefit_addon.io.bvh import read_bvh
from motionrefit_addon.io.humanoid_bvh import load_humanoid_bvh

BANDAI_TO_MIXAMO = {"joint_Root": "joint_Root", "Hips": "Hips", "Spine": "Spine", "Chest": "Spine2", "Neck": "Neck",
                    "Head": "Head"}
BANDAI_TO_UNREAL = {"joint_Root": "root", "Hips": "pelvis", "Spine": "spine_01", "Chest": "spine_03",
                    "Neck": "neck_01", "Head": "head"}
for _side, _mix, _ue in (("L", "Left", "l"), ("R", "Right", "r")):
    for _b, _m, _u in (("Shoulder", "Shoulder", "clavicle"), ("UpperArm", "Arm", "upperarm"),
                       ("LowerArm", "ForeArm", "lowerarm"), ("Hand", "Hand", "hand"), ("UpperLeg", "UpLeg", "thigh"),
                       ("LowerLeg", "Leg", "calf"), ("Foot", "Foot", "foot"), ("Toes", "ToeBase", "ball")):
        BANDAI_TO_MIXAMO[f"{_b}_{_side}"] = f"{_mix}{_m}"
        BANDAI_TO_UNREAL[f"{_b}_{_side}"] = f"{_u}_{_ue}"


def rename_bvh(src: Path, dst: Path, names: dict, prefix: str = "") -> Path:
    """A copy of ``src`` with its joints renamed (the motion untouched)."""
    text = src.read_text()
    text = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)\s*$", lambda m: m.group(1) + prefix + names[m.group(2)], text,
                  flags=re.M)
    dst.write_text(text)
    return dst


@pytest.fixture(scope="module")
def takes(bandai_takes):
    found = bandai_takes(["dataset-1_walk_normal", "dataset-2_raise-up-both-hands_feminine",
                          "dataset-2_kick_active", "dataset-1_dance_happy"])
    if not found:
        pytest.skip("no Bandai takes")
    return found


def test_generic_retarget_matches_the_bandai_loader(takes):
    for path in takes:
        clip, state, match = load_humanoid_bvh(path, generic=True)
        assert match.family == "bandai" and state is not None
        ref = bandai_keypoints(read_bvh(path))
        # same joints (the Bandai rest hand frames in bandai.json are the loader's HAND_FRAME_OFFSET)
        assert np.abs(keypoints(clip) - ref).max() < 1e-6, path.name
        # lengths are the rig's (= the neutral skeleton's for Bandai)
        assert np.allclose(clip.skeleton.bone_lengths[:22], load_bandai_clip(path).skeleton.bone_lengths[:22],
                           atol=5e-3)


def test_no_edit_round_trip_is_the_source(takes):
    for path in takes:
        clip, state, _ = load_humanoid_bvh(path, generic=True)
        rot, loc, changed = clip_to_rig(state, clip)
        assert not changed.any()
        assert np.array_equal(rot, state.motion.basis_rot) and np.array_equal(loc, state.motion.basis_loc)


def _rig_joints(state, rot, loc):
    _, pos = world_transforms(state.motion.rest_local, state.motion.parents, rot, loc)
    m = state.motion
    return {j: m.origin + m.scale * pos[:, m.index(b)] @ m.to_model.T
            for j, b in state.match.bones.items() if JOINT_INDEX[j] < 22}


def test_edit_is_reproduced_on_the_rig_bones(takes):
    clip, state, _ = load_humanoid_bvh(takes[0], generic=True)
    rot = np.array(clip.rotations)
    F = clip.num_frames
    bend = Q.from_axis_angle(np.linspace(0, 1.2, F)[:, None] * np.array([0.0, 0.0, 1.0]))
    rot[:, JOINT_INDEX["left_shoulder"]] = Q.multiply(rot[:, JOINT_INDEX["left_shoulder"]], bend)
    rot[:, JOINT_INDEX["left_elbow"]] = Q.multiply(rot[:, JOINT_INDEX["left_elbow"]], bend)
    edited = clip.with_(rotations=rot, root_positions=clip.root_positions + [0.0, 0.05, 0.1])
    new_rot, new_loc, changed = clip_to_rig(state, edited)
    names = {state.motion.names[b] for b in np.nonzero(changed)[0]}
    assert names == {"Hips", "UpperArm_L", "LowerArm_L"}  # pelvis location, the two edited bones
    want = joint_positions(edited)
    got = _rig_joints(state, new_rot, new_loc)
    err = max(np.abs(got[j] - want[:, JOINT_INDEX[j]]).max() for j in got)
    assert err < 1e-6  # metres
    # everything the edit did not touch keeps the source's own values (fingers-free Bandai: the rest)
    keep = ~changed
    assert np.array_equal(new_rot[:, keep], state.motion.basis_rot[:, keep])


@pytest.mark.parametrize("names, prefix, family", [(BANDAI_TO_MIXAMO, "mixamorig1:", "mixamo"),
                                                   (BANDAI_TO_UNREAL, "", "unreal")])
def test_renamed_skeleton_reads_like_the_original(takes, tmp_path, names, prefix, family):
    src = takes[0]
    renamed = rename_bvh(src, tmp_path / "take.bvh", names, prefix)
    clip, state, match = load_humanoid_bvh(renamed)
    assert match.family == family and match.prefix == prefix
    original, _, _ = load_humanoid_bvh(src, generic=True)
    # the 22 body joints (keypoints) are the same; eyes/knuckles come from a default calibration
    assert np.abs(keypoints(clip)[:, :22] - keypoints(original)[:, :22]).max() < 1e-6
    rot, loc, changed = clip_to_rig(state, clip)
    assert not changed.any()


def test_renamed_bandai_file_loads_through_the_bandai_loader(takes, tmp_path):
    walk = shutil.copy(takes[0], tmp_path / "walk.bvh")
    clip, state, match = load_humanoid_bvh(walk)
    original = load_bandai_clip(takes[0])
    assert state is None and match.family == "bandai"
    assert np.array_equal(clip.rotations, original.rotations)
    assert np.array_equal(clip.root_positions, original.root_positions)
    assert clip.meta["source"] == str(walk) and "content" not in clip.meta


def test_non_humanoid_bvh_is_refused_with_the_missing_joints(tmp_path):
    bvh = tmp_path / "snake.bvh"
    bvh.write_text("HIERARCHY\nROOT Body\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition "
                   "Zrotation Xrotation Yrotation\n JOINT Tail\n {\n  OFFSET 0 0 -10\n  CHANNELS 3 Zrotation "
                   "Xrotation Yrotation\n  End Site\n  {\n   OFFSET 0 0 -10\n  }\n }\n}\nMOTION\nFrames: 2\n"
                   "Frame Time: 0.0333333\n0 0 0 0 0 0 0 0 0\n0 0 0 0 0 0 0 0 0\n")
    with pytest.raises(RigMapError) as err:
        load_humanoid_bvh(bvh)
    msg = str(err.value)
    assert "snake.bvh" in msg and "left_hip" in msg and "right_wrist" in msg and "rig map" in msg


def test_units_are_guessed_from_the_leg(takes, tmp_path):
    clip, _, _ = load_humanoid_bvh(rename_bvh(takes[0], tmp_path / "a.bvh", BANDAI_TO_MIXAMO))
    assert clip.meta["bvh_unit"] == "cm" and clip.meta["bvh_scale"] == 0.01
    hip, knee, ankle = (JOINT_INDEX[n] for n in ("left_hip", "left_knee", "left_ankle"))
    leg = clip.skeleton.bone_lengths[knee] + clip.skeleton.bone_lengths[ankle]
    assert 0.7 < leg < 0.9


def test_cli_rig_map_option(takes, tmp_path, capsys):
    """``edit --rig-map``: auto detection, a family name, and a user map file for custom bone names."""
    from motionrefit_addon.cli import run
    from motionrefit_addon.core.rigmap import save_rig_map

    tiny = Path(__file__).resolve().parents[1] / "engine" / "data" / "tiny_weights"
    mixamo = rename_bvh(takes[0], tmp_path / "mixamo.bvh", BANDAI_TO_MIXAMO, "mixamorig:")
    custom_names = {k: f"bone{i}" for i, k in enumerate(BANDAI_TO_MIXAMO)}
    custom = rename_bvh(takes[0], tmp_path / "custom.bvh", custom_names)
    args = ["-i", "raise the left arm", "--weights", tiny, "--steps", "1", "-q"]
    for src, rig_map in ((mixamo, "auto"), (mixamo, "mixamo")):
        assert run(["edit", src, "-o", tmp_path / "a.npz", "--rig-map", rig_map, *args]) == 0, capsys.readouterr().err
    assert run(["edit", custom, "-o", tmp_path / "b.npz", *args]) == 1
    err = capsys.readouterr().err
    assert "custom.bvh" in err and "left_elbow" in err
    # a map naming the custom bones (joint -> bone, as the mapping panel/preset saves it)
    by_joint = {"pelvis": "Hips", "spine1": "Spine", "spine3": "Chest", "neck": "Neck", "head": "Head"}
    for side, s in (("left", "L"), ("right", "R")):
        for joint, bone in (("hip", "UpperLeg"), ("knee", "LowerLeg"), ("ankle", "Foot"), ("foot", "Toes"),
                            ("collar", "Shoulder"), ("shoulder", "UpperArm"), ("elbow", "LowerArm"), ("wrist", "Hand")):
            by_joint[f"{side}_{joint}"] = f"{bone}_{s}"
    path = save_rig_map({j: custom_names[b] for j, b in by_joint.items()}, tmp_path / "my_rig.json")
    assert run(["edit", custom, "-o", tmp_path / "c.npz", "--rig-map", path, *args]) == 0, capsys.readouterr().err
    from motionrefit_addon.io.npz import read_npz
    a, c = read_npz(tmp_path / "a.npz"), read_npz(tmp_path / "c.npz")
    assert a.num_frames == c.num_frames


def test_mapped_heads_are_the_clip_joints_on_the_rig(takes):
    """``mapped_heads``: where the clip puts each mapped bone's head, in the rig's own units and axes; on a
    rig whose mapped bones hang under each other it is where clip_to_rig's bases put them (with and
    without an edit), and with no edit it is the source's heads."""
    from motionrefit_addon.core.retarget import mapped_heads
    clip, state, _ = load_humanoid_bvh(takes[0], generic=True)
    m = state.motion
    src = world_transforms(m.rest_local, m.parents, m.basis_rot, m.basis_loc)[1][:, list(state.bones)]
    assert np.abs(mapped_heads(state, clip) - src).max() < 1e-6 / m.scale
    rot = clip.rotations.copy()
    rot[:, JOINT_INDEX["spine1"]] = Q.multiply(Q.from_axis_angle(np.array([0.4, 0.0, 0.0])), rot[:, JOINT_INDEX["spine1"]])
    edited = clip.with_(rotations=rot)
    r, loc, _ = clip_to_rig(state, edited)
    fk = world_transforms(m.rest_local, m.parents, r, loc)[1][:, list(state.bones)]
    heads = mapped_heads(state, edited)
    assert np.abs(heads - src).max() * m.scale > 0.05 and np.abs(heads - fk).max() < 1e-6 / m.scale
