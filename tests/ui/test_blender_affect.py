"""The panel's Affect inside Blender (4.2, 5.0 and 5.2): the dropdown reaches the edit, the new action stores
the choice and what it resolved to, the held bones are keyed with the source's rotations, and the panel shows
what Auto chose."""
from __future__ import annotations

import types
from unittest import mock

import numpy as np
import pytest

pytestmark = pytest.mark.blender
bpy = pytest.importorskip("bpy")

from motionrefit_addon.blender.action_io import read_action  # noqa: E402
from motionrefit_addon.blender.edited_action import affect_summary, edit_metadata, stored_settings  # noqa: E402
from motionrefit_addon.core.affect import CHOICES, PARTS, held_joints  # noqa: E402


def _edit(weights, **settings):
    for key, value in settings.items():
        setattr(bpy.context.scene.motionrefit, key, value)
    return bpy.ops.motionrefit.edit(weights_folder=str(weights))


def _panel_labels():
    from motionrefit_addon.blender.ui import MOTIONREFIT_PT_edit
    layout = mock.MagicMock()
    MOTIONREFIT_PT_edit.draw(types.SimpleNamespace(layout=layout), bpy.context)
    props = [c.args[1] for c in layout.mock_calls if c[0].split(".")[-1] == "prop"]
    labels = [c.kwargs.get("text", "") for c in layout.mock_calls if c[0].split(".")[-1] == "label"]
    return props, labels


def test_the_dropdown_lists_every_choice_and_defaults_to_auto(registered_addon, empty_scene):
    prop = bpy.types.Scene.bl_rna.properties["motionrefit"].fixed_type.properties["affect"]
    assert [item.identifier for item in prop.enum_items] == list(CHOICES)
    assert [item.name for item in prop.enum_items] == [label for label, _ in CHOICES.values()]
    assert bpy.context.scene.motionrefit.affect == "auto"


@pytest.mark.parametrize("choice", ["right_arm", "legs"])
def test_the_panels_affect_reaches_the_stored_action(rig_with_action, tiny_weights, choice):
    obj, source = rig_with_action
    assert _edit(tiny_weights, instruction="make it different", seed=3, quality="DRAFT", affect=choice) == {"FINISHED"}
    new = obj.animation_data.action
    meta = edit_metadata(new)
    assert meta["settings"]["affect"] == choice and stored_settings(new).affect == choice
    free = CHOICES[choice][1]
    assert meta["affect_parts"] == ",".join(free) and meta["affect_source"] == "choice"
    edited, original = read_action(obj, new), read_action(obj, source)
    held = held_joints(p for p in PARTS if p not in free)
    dot = np.abs(np.sum(edited.rotations[:, held] * original.rotations[:, held], axis=-1))
    assert dot.min() > 1.0 - 1e-6                                   # keyed from the source's own rotations
    props, labels = _panel_labels()
    assert "affect" in props
    assert f"Affect: {CHOICES[choice][0]}" in labels, labels


def test_the_panel_shows_what_auto_resolved_to(rig_with_action, tiny_weights):
    obj, source = rig_with_action
    assert _edit(tiny_weights, instruction="wave with the right hand", seed=1, quality="DRAFT",
                 affect="auto") == {"FINISHED"}
    meta = edit_metadata(obj.animation_data.action)
    assert meta["settings"]["affect"] == "auto" and meta["affect_parts"] == "right_arm"
    assert meta["affect_source"] == "word_rule"                     # the tiny weights have no part head
    _, labels = _panel_labels()
    assert "Affect: Auto \u2192 right arm" in labels                 # whole: short enough for the sidebar
    assert affect_summary({"settings": {}}) == ""                   # an edit stored before Affect existed
