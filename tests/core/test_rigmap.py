"""Rig maps as data: every family file loads, names match order-free with prefixes/suffixes
tolerated, the right family wins, and a non-humanoid gets a report of what is missing."""
from __future__ import annotations

import json
import random

import pytest

from motionrefit_addon.core.rigmap import (BODY_JOINTS, REQUIRED_BODY_JOINTS, RigMapError, builtin_maps,
                                           detect_rig_map, load_rig_map, mirror_name, override_match,
                                           save_rig_map)

# Real bone names (public rigs): the Mixamo Y Bot, Epic's UE4 mannequin, UE5 Manny, CMU 01_02.bvh,
# a generated Rigify human (ORG/DEF/MCH and controls), Auto-Rig Pro deform bones, VRM.
MIXAMO = ("Hips Spine Spine1 Spine2 Neck Head HeadTop_End LeftEye RightEye LeftShoulder LeftArm LeftForeArm "
          "LeftHand LeftHandThumb1 LeftHandThumb2 LeftHandIndex1 LeftHandIndex2 LeftHandMiddle1 LeftHandRing1 "
          "LeftHandPinky1 RightShoulder RightArm RightForeArm RightHand RightHandIndex1 RightHandRing1 "
          "LeftUpLeg LeftLeg LeftFoot LeftToeBase LeftToe_End RightUpLeg RightLeg RightFoot RightToeBase "
          "RightToe_End").split()
UE4 = ("root pelvis spine_01 spine_02 spine_03 neck_01 head clavicle_l upperarm_l lowerarm_l hand_l "
       "index_01_l ring_01_l lowerarm_twist_01_l upperarm_twist_01_l clavicle_r upperarm_r lowerarm_r hand_r "
       "index_01_r ring_01_r thigh_l calf_l foot_l ball_l thigh_twist_01_l calf_twist_01_l thigh_r calf_r "
       "foot_r ball_r ik_foot_root ik_foot_l ik_foot_r ik_hand_root ik_hand_gun ik_hand_l ik_hand_r").split()
UE5 = UE4 + "spine_04 spine_05 neck_02 index_metacarpal_l ring_metacarpal_l".split()
CMU = ("Hips LHipJoint LeftUpLeg LeftLeg LeftFoot LeftToeBase RHipJoint RightUpLeg RightLeg RightFoot "
       "RightToeBase LowerBack Spine Spine1 Neck Neck1 Head LeftShoulder LeftArm LeftForeArm LeftHand "
       "LeftFingerBase LeftHandIndex1 LThumb RightShoulder RightArm RightForeArm RightHand RightFingerBase "
       "RightHandIndex1 RThumb").split()
RIGIFY = ["root", "torso", "hips", "chest", "spine_fk", "spine_fk.001", "neck", "head", "MCH-spine"]
for _b in ("spine", "spine.001", "spine.002", "spine.003", "spine.004", "spine.005", "spine.006"):
    RIGIFY += ["ORG-" + _b, "DEF-" + _b]
for _s in ("L", "R"):
    for _b in ("thigh", "shin", "foot", "toe", "shoulder", "upper_arm", "forearm", "hand", "f_index.01",
               "f_ring.01", "palm.01"):
        RIGIFY += [f"ORG-{_b}.{_s}", f"DEF-{_b}.{_s}", f"{_b}_fk.{_s}", f"MCH-{_b}_ik.{_s}"]
    RIGIFY += [f"DEF-thigh.{_s}.001", f"hand_ik.{_s}", f"foot_ik.{_s}", f"upper_arm_parent.{_s}", f"thigh_parent.{_s}"]
ARP = ("c_traj root.x spine_01.x spine_02.x neck.x head.x thigh_stretch.l leg_stretch.l foot.l toes_01.l "
       "thigh_twist.l shoulder.l arm_stretch.l forearm_stretch.l hand.l forearm_twist.l thigh_stretch.r "
       "leg_stretch.r foot.r toes_01.r shoulder.r arm_stretch.r forearm_stretch.r hand.r").split()


def test_every_family_file_loads_and_maps_the_body():
    maps = builtin_maps()
    families = {m.family for m in maps}
    assert {"smplx_mpi", "smplx_meshcapade", "mixamo", "rigify", "unreal", "autorigpro", "cmu", "bandai",
            "vrm"} <= families
    for m in maps:
        assert set(REQUIRED_BODY_JOINTS) <= set(m.joints), m.family
        for j in m.joints:  # the right side is mirrored from the left
            if j.startswith("left_"):
                assert "right_" + j[5:] in m.joints


@pytest.mark.parametrize("name, mirrored", [
    ("LeftUpLeg", "RightUpLeg"), ("thigh.L", "thigh.R"), ("f_index.01.L", "f_index.01.R"),
    ("thigh_l", "thigh_r"), ("UpperLeg_L", "UpperLeg_R"), ("thigh_stretch.l", "thigh_stretch.r"),
    ("leftUpperLeg", "rightUpperLeg"), ("L_Thigh", "R_Thigh"), ("LThumb", "RThumb"), ("Spine", "Spine")])
def test_mirror_name(name, mirrored):
    assert mirror_name(name) == mirrored


@pytest.mark.parametrize("names, family, prefix, spine", [
    (MIXAMO, "mixamo", "", ("Spine", "Spine1", "Spine2")),
    (["mixamorig:" + n for n in MIXAMO], "mixamo", "mixamorig:", None),
    (["mixamorig1:" + n for n in MIXAMO], "mixamo", "mixamorig1:", None),
    (["mixamorig_" + n for n in MIXAMO], "mixamo", "mixamorig_", None),
    (UE4, "unreal", "", ("spine_01", "spine_02", "spine_03")),
    (UE5, "unreal", "", ("spine_01", "spine_03", "spine_05")),
    (CMU, "cmu", "", ("LowerBack", "Spine", "Spine1")),
    (RIGIFY, "rigify", "ORG-", ("ORG-spine.001", "ORG-spine.002", "ORG-spine.003")),
    (ARP, "autorigpro", "", ("spine_01.x", None, "spine_02.x")),
])
def test_detects_family_order_free(names, family, prefix, spine):
    shuffled = list(names)
    random.Random(3).shuffle(shuffled)
    match = detect_rig_map(shuffled)
    assert match.family == family and match.prefix == prefix and match.complete, match.report()
    if spine is not None:
        assert tuple(match.bones.get(j) for j in ("spine1", "spine2", "spine3")) == spine
    assert set(match.unmapped) == set(names) - set(match.bones.values())
    report = match.report()
    assert family in report and "pelvis" in report


def test_case_and_separator_tolerance_and_namespaces():
    names = ["Armature|" + n.replace("Left", "left_").replace("Right", "right_") for n in MIXAMO]
    match = detect_rig_map(names, rig_map="mixamo")
    assert match.complete and match.bones["left_elbow"] == "Armature|left_ForeArm"
    rig = [n.replace(".L", "_l").replace(".R", "_r") for n in RIGIFY]
    match = detect_rig_map(rig)
    assert match.family == "rigify" and match.bones["left_hip"] == "ORG-thigh_l"


def test_hierarchy_is_checked():
    parents = {n: None for n in MIXAMO}
    chain = ["Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase"]
    for a, b in zip(chain, chain[1:]):
        parents[b] = a
    parents["LeftLeg"] = "RightUpLeg"  # a left knee under the right hip
    match = detect_rig_map(MIXAMO, parents, rig_map="mixamo")
    assert not match.complete and any("'LeftLeg'" in p for p in match.problems)


def test_non_humanoid_lists_what_is_missing():
    names = ["Body", "Tail", "Tail.001", "Wing.L", "Wing.R", "Neck", "Head"]
    match = detect_rig_map(names)
    assert not match.complete
    with pytest.raises(RigMapError) as err:
        match.require_complete("rig 'Dragon'")
    msg = str(err.value)
    assert "rig 'Dragon'" in msg and "rig map" in msg
    for joint in ("pelvis", "left_hip", "left_elbow", "right_wrist"):
        assert joint in msg


def test_user_map_file_round_trip(tmp_path):
    mapping = {j: f"bone_{j}" for j in BODY_JOINTS}
    path = save_rig_map(mapping, tmp_path / "my_rig.json")
    m = load_rig_map(path)
    assert m.joints["left_wrist"] == ("bone_left_wrist",)
    match = detect_rig_map(list(mapping.values()) + ["prop"], rig_map=path)
    assert match.complete and match.bones == mapping and match.unmapped == ("prop",)
    (tmp_path / "bad.json").write_text(json.dumps({"joints": {"hips": ["Hips"]}}))
    with pytest.raises(RigMapError, match="not an SMPL-X joint"):
        load_rig_map(tmp_path / "bad.json")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(RigMapError, match="not valid JSON"):
        load_rig_map(tmp_path / "broken.json")


def test_short_reason_and_user_overrides():
    """What the Edit button says on a rig it cannot edit, and the Rig Mapping panel's picks on top of
    detection: missing joints filled, a wrong pick reported, a bone taken from the joint that had it."""
    assert detect_rig_map(MIXAMO).short_reason() == ""
    chain = ["Bone", "Bone.001", "Bone.002"]
    assert detect_rig_map(chain).short_reason() == (
        f"Not a humanoid rig: {len(REQUIRED_BODY_JOINTS)} of {len(REQUIRED_BODY_JOINTS)} joints unmatched "
        "\u2014 set them under Rig Mapping")
    names = [{"LeftUpLeg": "Oberschenkel_L", "RightHand": "Handgelenk_R"}.get(n, n) for n in MIXAMO]
    match = detect_rig_map(names)
    assert match.missing == ("left_hip", "right_wrist")
    assert match.short_reason() == ("2 of 21 joints unmatched (left_hip, right_wrist) \u2014 set them under "
                                    "Rig Mapping")
    fixed = override_match(match, {"left_hip": "Oberschenkel_L", "right_wrist": "Handgelenk_R"}, names)
    assert fixed.complete and fixed.family == "mixamo" and fixed.bones["left_hip"] == "Oberschenkel_L"
    assert "Oberschenkel_L" not in fixed.unmapped
    # a bone the rig lacks is a problem, named; an empty pick keeps detection's bone
    wrong = override_match(fixed, {"left_knee": "Knie_L", "pelvis": ""}, names)
    assert not wrong.complete and "'Knie_L'" in wrong.short_reason() and wrong.bones["pelvis"] == "Hips"
    # a bone picked for another joint leaves the joint that had it
    moved = override_match(fixed, {"spine3": "Spine1"}, names)
    assert moved.bones["spine3"] == "Spine1" and moved.bones.get("spine2") != "Spine1"
    with pytest.raises(RigMapError, match="not an SMPL-X joint"):
        override_match(fixed, {"hips": "Hips"}, names)
