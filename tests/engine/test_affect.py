"""Affect through the real engine (tiny random-weight networks: they move every part, so whatever stays put
was held): each explicit choice's held joints equal the source at full rate on a 25 fps clip; Auto without a
part head uses the word rule; the choice and what it resolved to are stored; CLI --affect and the batch key."""
from __future__ import annotations

import json

import numpy as np
import pytest

from motionrefit_addon.cli import run
from motionrefit_addon.core import engine
from motionrefit_addon.core.affect import CHOICES, PARTS, held_joints
from motionrefit_addon.core.fk import joint_positions
from motionrefit_addon.core.skeleton import EDIT_PART_JOINTS, PARENTS
from motionrefit_addon.demo import walk_clip
from motionrefit_addon.io.npz import read_npz, write_npz


@pytest.fixture(scope="module")
def editor(tiny_weights):
    return engine.get_editor(tiny_weights)


@pytest.fixture(scope="module")
def walk25():
    return walk_clip(3.0, 25.0)          # 76 frames at 25 fps: not the corpus's 30


def _same_rotation(a, b):
    """Largest angle (radians) between two quaternion arrays, sign-blind."""
    return float(np.max(2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0))))


@pytest.mark.parametrize("choice", [c for c in CHOICES if c not in ("auto", "whole_body")])
def test_each_choice_holds_its_joints_to_the_source_at_full_rate(editor, walk25, choice):
    out = editor.edit(walk25, "make it different", editor.settings(seed=2, affect=choice))
    assert out.fps == walk25.fps and out.num_frames == walk25.num_frames
    free = CHOICES[choice][1]
    held = held_joints(p for p in PARTS if p not in free)
    assert out.meta["affect_parts"] == ",".join(free) and out.meta["affect"]["source"] == "choice"
    assert out.meta["settings"]["affect"] == choice
    assert _same_rotation(out.rotations[:, held], walk25.rotations[:, held]) < 1e-6
    # the free parts did change (the random networks move everything they are allowed to)
    free_joints = [j for p in free for j in EDIT_PART_JOINTS[p] if j < 22]
    assert _same_rotation(out.rotations[:, free_joints], walk25.rotations[:, free_joints]) > 0.05
    # joints whose whole chain up to the pelvis is held are the source in world space, the root's path included
    if "root" not in free:
        np.testing.assert_allclose(out.root_positions, walk25.root_positions, atol=1e-9)
        chain_held = [j for j in range(len(PARENTS)) if held[j] and all(held[a] for a in _ancestors(j))]
        np.testing.assert_allclose(joint_positions(out)[:, chain_held], joint_positions(walk25)[:, chain_held],
                                   atol=1e-6)
    else:
        assert np.abs(out.root_positions - walk25.root_positions).max() > 0.01


def _ancestors(j):
    out = []
    while PARENTS[j] >= 0:
        j = PARENTS[j]
        out.append(j)
    return out


def test_whole_body_locks_nothing_and_a_range_keeps_its_outside(editor, walk25):
    whole = editor.edit(walk25, "raise the left arm", editor.settings(seed=2, affect="whole_body"))
    assert whole.meta["affect_parts"] == ",".join(PARTS)
    assert np.abs(whole.root_positions - walk25.root_positions).max() > 0.01
    ranged = editor.edit(walk25, "raise the left arm", editor.settings(seed=2, affect="left_arm", frames=(20, 60)))
    held = held_joints(p for p in PARTS if p != "left_arm")
    assert _same_rotation(ranged.rotations[:, held], walk25.rotations[:, held]) < 1e-6
    np.testing.assert_array_equal(ranged.rotations[:19], walk25.rotations[:19])


def test_auto_without_a_part_head_reads_the_word_rule(editor, walk25):
    assert editor.part_head is None
    out = editor.edit(walk25, "wave with the right hand", editor.settings(seed=1))
    assert out.meta["settings"]["affect"] == "auto"
    assert out.meta["affect_parts"] == "right_arm" and out.meta["affect"]["source"] == "word_rule"
    np.testing.assert_allclose(out.root_positions, walk25.root_positions, atol=1e-9)
    style = editor.edit(walk25, "walk like an old man", editor.settings(seed=1))
    assert style.meta["affect_parts"] == ",".join(PARTS) and style.meta["affect"]["held"] == []


def test_cli_affect_and_the_batch_key(tmp_path, tiny_weights, capsys):
    src = tmp_path / "walk.npz"
    write_npz(walk_clip(2.0, 25.0), src)
    out = tmp_path / "legs.npz"
    assert run(["edit", str(src), "-i", "stomp", "-o", str(out), "--weights", str(tiny_weights), "-q",
                "--affect", "legs"]) == 0
    edited, source = read_npz(out), read_npz(src)
    arms = held_joints(["left_arm", "right_arm", "head_torso"])
    assert _same_rotation(edited.rotations[:, arms], source.rotations[:, arms]) < 1e-6
    assert run(["edit", str(src), "-i", "x", "-o", str(out), "--weights", str(tiny_weights), "--affect", "tail"]) == 2
    assert "--affect" in capsys.readouterr().err
    jobs = tmp_path / "jobs.json"
    jobs.write_text(json.dumps({"defaults": {"affect": "head_torso"},
                                "jobs": [{"input": "walk.npz", "instruction": "nod", "output": "nod.npz"},
                                         {"input": "walk.npz", "instruction": "nod", "output": "bad.npz",
                                          "affect": "tail"}]}))
    assert run(["batch", str(jobs), "--weights", str(tiny_weights), "--workers", "1", "-q"]) == 1
    printed = capsys.readouterr()
    assert '"affect"' in printed.out + printed.err and not (tmp_path / "bad.npz").exists()
    nod = read_npz(tmp_path / "nod.npz")
    legs = held_joints(["legs", "root", "left_arm", "right_arm"])
    assert _same_rotation(nod.rotations[:, legs], source.rotations[:, legs]) < 1e-6


def test_variations_hold_every_candidate_as_the_single_edit_does(editor, walk25):
    """Several seeds in one batched run: the hold wraps the batched network call, so every candidate keeps the
    held parts, and candidate i is the single edit with its seed."""
    settings = editor.settings(seed=4, affect="right_arm")
    outs = editor.edit_variations(walk25, "wave", settings, 3)
    held = held_joints(p for p in PARTS if p != "right_arm")
    for i, out in enumerate(outs):
        assert out.meta["affect_parts"] == "right_arm"
        assert _same_rotation(out.rotations[:, held], walk25.rotations[:, held]) < 1e-6
        np.testing.assert_allclose(out.root_positions, walk25.root_positions, atol=1e-9)
        single = editor.edit(walk25, "wave", settings.variation(i))
        np.testing.assert_allclose(joint_positions(out), joint_positions(single), atol=1e-5)
    assert np.abs(joint_positions(outs[0]) - joint_positions(outs[1])).max() > 1e-3   # the seeds differ
