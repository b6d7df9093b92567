"""io/usd.py: UsdSkel stage written from Clips, read back with usd-core (no bpy)."""
from __future__ import annotations

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom, UsdSkel  # noqa: E402

from motionrefit_addon.core import fk  # noqa: E402
from motionrefit_addon.core import quaternion as Q  # noqa: E402
from motionrefit_addon.core.axes import points_to_blender  # noqa: E402
from motionrefit_addon.core.clip import Clip  # noqa: E402
from motionrefit_addon.core.skeleton import JOINT_NAMES, PARENTS, neutral_skeleton  # noqa: E402
from motionrefit_addon.io.usd import joint_paths, write_usd_skel  # noqa: E402


def _random_clip(frames=12, fps=30.0, start=1, seed=0, name="Walk | raise left arm", scale=1.0):
    rng = np.random.default_rng(seed)
    sk = neutral_skeleton()
    sk = type(sk)(sk.offsets * scale, name="scaled")
    rot = Q.from_axis_angle(rng.normal(size=(frames, 55, 3)) * 0.6)
    root = sk.offsets[0] + rng.normal(size=(frames, 3)) * 0.3
    return Clip(fps, sk, rot, root, start_frame=start,
                meta={"name": name, "instruction": "raise left arm", "seed": 7, "guidance": np.float64(2.5)})


def _skel_and_anim(stage):
    skels = [UsdSkel.Skeleton(p) for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]
    return skels


def _world_joint_positions(skel, time):
    query = UsdSkel.Cache().GetSkelQuery(skel)
    xforms = query.ComputeJointSkelTransforms(Usd.TimeCode(time))
    skel_mats = np.array([np.array(m) for m in xforms])           # (J, 4, 4) row-vector
    world = np.array(skel.ComputeLocalToWorldTransform(Usd.TimeCode(time)))
    return skel_mats[:, 3, :3] @ world[:3, :3] + world[3, :3]


@pytest.mark.parametrize("up_axis", ["Z", "Y"])
def test_joint_positions_match_fk(tmp_path, up_axis):
    clip = _random_clip(frames=10, start=5, scale=1.3)
    path = write_usd_skel(clip, tmp_path / "clip.usda", up_axis=up_axis)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == up_axis
    assert stage.GetTimeCodesPerSecond() == 30.0 and stage.GetFramesPerSecond() == 30.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (5.0, 14.0)
    (skel,) = _skel_and_anim(stage)
    anim_prim = UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets()[0]
    anim = UsdSkel.Animation(stage.GetPrimAtPath(anim_prim))
    assert anim.GetRotationsAttr().GetTimeSamples() == [float(f) for f in range(5, 15)]
    expected = fk.joint_positions(clip)
    if up_axis == "Z":
        expected = points_to_blender(expected)
    err = max(np.abs(_world_joint_positions(skel, 5 + i) - expected[i]).max() for i in range(10))
    assert err < 1e-5
    # Topology validates and tokens are ancestor paths.
    topo = UsdSkel.Topology(skel.GetJointsAttr().Get())
    assert topo.Validate()[0]
    assert list(skel.GetJointsAttr().Get())[:4] == ["pelvis", "pelvis/left_hip", "pelvis/right_hip",
                                                     "pelvis/spine1"]
    # The rest pose reproduces the skeleton's rest positions.
    bind = np.array([np.array(m) for m in skel.GetBindTransformsAttr().Get()])[:, 3, :3]
    np.testing.assert_allclose(bind, clip.skeleton.rest_positions(), atol=1e-12)


def test_metadata_and_several_clips(tmp_path):
    a = _random_clip(frames=4, start=1, seed=1, name="Walk | wave")
    b = _random_clip(frames=6, start=10, seed=2, name="Walk | wave")  # same name: made unique
    path = write_usd_skel([a, b], tmp_path / "two.usdc")
    stage = Usd.Stage.Open(str(path))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 15.0)
    skels = _skel_and_anim(stage)
    assert len(skels) == 2
    assert len({s.GetPath().GetParentPath() for s in skels}) == 2
    anim = stage.GetPrimAtPath(UsdSkel.BindingAPI(skels[0].GetPrim()).GetAnimationSourceRel().GetTargets()[0])
    data = anim.GetCustomData()["motionrefit"]
    assert data["instruction"] == "raise left arm" and data["seed"] == 7 and data["guidance"] == 2.5
    assert stage.GetDefaultPrim().GetPath() == "/MotionReFit"


def test_the_edit_settings_are_a_nested_dictionary(tmp_path):
    from motionrefit_addon.core.settings import EditSettings

    settings = EditSettings(frames=(3, 9), seed=4, root_guidance=None).as_dict()
    clip = _random_clip()
    clip = clip.with_(meta={**clip.meta, "settings": settings})
    stage = Usd.Stage.Open(str(write_usd_skel(clip, tmp_path / "s.usda")))
    anim = next(p for p in stage.Traverse() if p.IsA(UsdSkel.Animation))
    stored = anim.GetCustomData()["motionrefit"]["settings"]
    assert {k: (list(v) if k == "frames" else v) for k, v in stored.items()} == \
        {k: v for k, v in settings.items() if v is not None}         # None (root_guidance) is left out
    assert "root_guidance" not in stored and stored["steps"] == 25


def test_errors_leave_no_file(tmp_path):
    a = _random_clip(fps=30.0)
    b = _random_clip(fps=24.0)
    with pytest.raises(ValueError, match="one frame rate"):
        write_usd_skel([a, b], tmp_path / "bad.usda")
    with pytest.raises(ValueError, match="up_axis"):
        write_usd_skel(a, tmp_path / "bad.usda", up_axis="X")
    with pytest.raises(ValueError, match=r"\.usd"):
        write_usd_skel(a, tmp_path / "bad.fbx")
    assert list(tmp_path.iterdir()) == []


def test_joint_paths_rejects_bad_order():
    assert joint_paths(JOINT_NAMES, PARENTS)[15] == "pelvis/spine1/spine2/spine3/neck/head"
    with pytest.raises(ValueError, match="parents must come before"):
        joint_paths(["a", "b"], [1, -1])


def test_missing_pxr_is_a_clear_error(tmp_path, monkeypatch):
    import sys
    from motionrefit_addon.io.usd import UsdUnavailableError
    for name in [m for m in sys.modules if m == "pxr" or m.startswith("pxr.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "pxr", None)   # "import pxr" now fails as if usd-core were absent
    with pytest.raises(UsdUnavailableError, match="pip install usd-core"):
        write_usd_skel(_random_clip(), tmp_path / "x.usda")
    assert not (tmp_path / "x.usda").exists()
