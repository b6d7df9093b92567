"""A humanoid BVH that is not on the SMPL-X tree is written back on its own hierarchy (names, offsets,
channel orders, End Sites): exactly the source with no edit, the edited joints where the edit puts
them, the joints the edit does not drive with their channel values untouched; through the CLI too."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from motionrefit_addon.cli import run
from motionrefit_addon.core import quaternion as Q
from motionrefit_addon.core.fk import joint_positions
from motionrefit_addon.core.skeleton import JOINT_INDEX
from motionrefit_addon.io.bvh import read_bvh
from motionrefit_addon.io.humanoid_bvh import load_humanoid_bvh, rig_bvh_text, write_rig_bvh

# Bandai joint -> Mixamo name (a real Bandai capture renamed: a BVH no SMPL-X reader knows)
MIXAMO = {"Hips": "Hips", "Spine": "Spine", "Chest": "Spine2", "Neck": "Neck", "Head": "Head"}
for _side, _mix in (("L", "Left"), ("R", "Right")):
    for _b, _m in (("Shoulder", "Shoulder"), ("UpperArm", "Arm"), ("LowerArm", "ForeArm"), ("Hand", "Hand"),
                   ("UpperLeg", "UpLeg"), ("LowerLeg", "Leg"), ("Foot", "Foot"), ("Toes", "ToeBase")):
        MIXAMO[f"{_b}_{_side}"] = f"{_mix}{_m}"


@pytest.fixture(scope="module")
def mixamo_bvh(bandai_bvh, tmp_path_factory) -> Path:
    hits = [p for p in bandai_bvh if p.stem.startswith("dataset-1_walk_normal_")]
    if not hits:
        pytest.skip("no Bandai walk take")
    text = hits[0].read_text()
    text = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)\s*$",
                  lambda m: m.group(1) + "mixamorig:" + MIXAMO.get(m.group(2), m.group(2)), text, flags=re.M)
    path = tmp_path_factory.mktemp("own-skeleton") / "walk_mixamo.bvh"
    path.write_text(text)
    return path


def _same_hierarchy(a, b) -> None:
    assert a.names == b.names and a.parents == b.parents and a.channels == b.channels
    np.testing.assert_allclose(a.offsets, b.offsets, atol=1e-6)
    assert all((x is None) == (y is None) for x, y in zip(a.end_sites, b.end_sites))
    assert a.num_frames == b.num_frames and a.frame_time == pytest.approx(b.frame_time, abs=1e-8)


def test_no_edit_gives_the_source_back(mixamo_bvh, tmp_path):
    src = read_bvh(mixamo_bvh)
    clip, state, match = load_humanoid_bvh(mixamo_bvh, motion=src)
    assert match.family == "mixamo" and state is not None
    out = write_rig_bvh(src, state, clip, tmp_path / "back.bvh")
    back = read_bvh(out)
    _same_hierarchy(src, back)
    np.testing.assert_allclose(back.frames, src.frames, atol=1e-5)  # the writer's 6 decimals


def test_an_edit_lands_on_the_own_skeleton(mixamo_bvh, tmp_path):
    src = read_bvh(mixamo_bvh)
    clip, state, _ = load_humanoid_bvh(mixamo_bvh, motion=src)
    # an "edit": the left shoulder swung up, growing over the clip; the pelvis moved 20 cm sideways
    rot = clip.rotations.copy()
    t = np.linspace(0.0, 1.0, clip.num_frames)[:, None]
    lift = Q.from_axis_angle(t * np.array([0.0, 0.0, 1.2]))
    rot[:, JOINT_INDEX["left_shoulder"]] = Q.multiply(lift, rot[:, JOINT_INDEX["left_shoulder"]])
    edited = clip.with_(rotations=rot, root_positions=clip.root_positions + t * np.array([0.2, 0.0, 0.0]))
    out = write_rig_bvh(src, state, edited, tmp_path / "edited.bvh")
    back = read_bvh(out)
    _same_hierarchy(src, back)
    reread, _, _ = load_humanoid_bvh(out, motion=back)
    got, want = joint_positions(reread)[:, :22], joint_positions(edited)[:, :22]
    assert np.abs(got - want).max() < 0.01
    assert np.abs(joint_positions(edited)[:, :22] - joint_positions(clip)[:, :22]).max() > 0.2
    # the unmapped joint above the hips keeps its values exactly
    for name in ("mixamorig:joint_Root",):
        j = src.index(name)
        np.testing.assert_array_equal(back.joint_channels(j), np.round(src.joint_channels(j), 6))
    # changed rotations are written continuous (no 360-degree jumps between frames)
    j = src.index("mixamorig:LeftArm")
    assert np.abs(np.diff(back.joint_channels(j)[:, 3:], axis=0)).max() < 30.0


def test_cli_writes_bvh_on_the_input_skeleton(mixamo_bvh, bandai_bvh, tmp_path, tiny_weights, capsys):
    src = read_bvh(mixamo_bvh)
    rc = run(["edit", mixamo_bvh, "-i", "raise the left arm", "-o", tmp_path / "out.bvh", "--weights", tiny_weights,
              "--steps", "1", "-q"])
    assert rc == 0, capsys.readouterr().err
    out = read_bvh(tmp_path / "out.bvh")
    _same_hierarchy(src, out)
    assert np.abs(out.frames - src.frames).max() > 1.0  # edited
    # a Bandai file too (retargeted on its own proportions for this output)
    walk = next(p for p in bandai_bvh if p.stem.startswith("dataset-1_walk_normal_"))
    rc = run(["edit", walk, "-i", "raise the left arm", "-o", tmp_path / "bandai.bvh", "--weights", tiny_weights,
              "--steps", "1", "-q"])
    assert rc == 0, capsys.readouterr().err
    _same_hierarchy(read_bvh(walk), read_bvh(tmp_path / "bandai.bvh"))


def test_rig_bvh_text_refuses_another_skeleton(mixamo_bvh, bandai_bvh):
    src = read_bvh(mixamo_bvh)
    clip, state, _ = load_humanoid_bvh(mixamo_bvh, motion=src)
    other = read_bvh(next(p for p in bandai_bvh if p.stem.startswith("dataset-1_walk_normal_")))
    with pytest.raises(ValueError, match="not read from this BVH"):
        rig_bvh_text(other, state, clip)
