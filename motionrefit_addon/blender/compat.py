"""Blender version differences for actions and F-curves (4.2 LTS, 4.4/4.5, 5.0), and the panel's one UI one.

* 4.2: legacy actions, ``action.fcurves.new(data_path, index=, action_group=)``.
* 4.4/4.5: slotted (layered) actions; ``action.fcurves`` still exists as a proxy of the first
  slot, but new code goes through ``action.layers[0].strips[0].channelbag(slot)``;
  ``channelbag.fcurves.new(data_path, index=)`` takes no group argument.
* 5.0+: legacy ``action.fcurves``/``groups``/``id_root`` are gone; ``channelbag.fcurves.new``
  takes ``group_name=``. ``bpy_extras.anim_utils.action_ensure_channelbag_for_slot`` (public in
  5.2's ``__all__``, present since 5.0) makes the layer, keyframe strip and channelbag of a slot: it
  is used wherever it exists, so a new action is laid out exactly as Blender's own importers do.

* UI: ``UILayout.prop(..., placeholder=)`` (a greyed hint in an empty text field) exists in 4.2.23, 5.0.1
  and 5.2.3 (it came in 4.1); :func:`prop_with_placeholder` leaves it out where a build lacks it.

Everything that differs between these versions lives here; ``action_io`` only calls these
helpers. Verified on bpy 4.2.23, 5.0.1 and 5.2.3 by ``tests/blender``; the 4.4/4.5 branches follow
the RNA signatures listed in ``/work/shared/reference/blender-extension.md`` §3.4.
"""
from __future__ import annotations

import bpy
from bpy_extras import anim_utils

#: True on Blender 4.4+ (slotted actions), False on 4.2/4.3 (legacy actions).
HAS_SLOTTED_ACTIONS: bool = "slots" in bpy.types.Action.bl_rna.properties.keys()

#: Name given to every slot this package creates: keeps slot auto-assignment working when the
#: user swaps between actions made here (same convention as Blender's BVH importer).
SLOT_NAME = "Slot"

#: Blender's own "layer + keyframe strip + channelbag for this slot" helper (5.0+), else ``None``.
ENSURE_CHANNELBAG = getattr(anim_utils, "action_ensure_channelbag_for_slot", None)


def bone_data_path(bone_name: str, prop: str) -> str:
    """``pose.bones["<name>"].<prop>`` with the name escaped like Blender does."""
    return 'pose.bones["%s"].%s' % (bpy.utils.escape_identifier(bone_name), prop)


def assigned_action(obj) -> "bpy.types.Action | None":
    """The action currently assigned to ``obj`` (``None`` when there is none)."""
    ad = obj.animation_data
    return ad.action if ad is not None else None


def assign_action(obj, action) -> None:
    """Make ``action`` the one animating ``obj`` (creating its animation data if needed); on 4.4+ with the
    slot that animates ``obj`` when Blender did not pick one itself."""
    if obj.animation_data is None:
        obj.animation_data_create()
    ad = obj.animation_data
    ad.action = action
    if HAS_SLOTTED_ACTIONS and action is not None and ad.action_slot is None and len(action.slots):
        slot = _slot_for(action, obj)
        if slot is not None:
            ad.action_slot = slot


def _slot_for(action, obj):
    """The slot of ``action`` that animates ``obj`` (4.4+), or ``None`` if it has none."""
    ad = obj.animation_data if obj is not None else None
    if ad is not None and ad.action == action and getattr(ad, "action_slot", None) is not None:
        return ad.action_slot
    slots = list(action.slots)
    if not slots:
        return None
    if obj is not None:
        # Prefer the slot named after the object, then one for objects, then the first.
        for slot in slots:
            if slot.identifier == "OB" + obj.name:
                return slot
    for slot in slots:
        id_type = getattr(slot, "target_id_type", None) or getattr(slot, "id_root", None)
        if id_type in (None, "OBJECT", "UNSPECIFIED"):
            return slot
    return slots[0]


def slot_identifier(action, obj=None) -> str | None:
    """Identifier of the slot of ``action`` whose F-curves animate ``obj`` (``None`` on 4.2 or
    when the action has no slot)."""
    if not HAS_SLOTTED_ACTIONS:
        return None
    slot = _slot_for(action, obj)
    return slot.identifier if slot is not None else None


def action_fcurves(action, obj=None, *, slot_identifier: str | None = None) -> list:
    """The F-curves of ``action`` that would animate ``obj``, as a list (may be empty).

    On 4.4+ this is the channelbag of the slot ``obj`` uses (or the best matching slot when the
    action is not assigned to ``obj``; or the slot called ``slot_identifier`` when given); on
    4.2 it is ``action.fcurves``.
    """
    if not HAS_SLOTTED_ACTIONS:
        return list(action.fcurves)
    if slot_identifier is not None:
        slot = next((s for s in action.slots if s.identifier == slot_identifier), None)
    else:
        slot = _slot_for(action, obj)
    if slot is None:
        return []
    curves: list = []
    for layer in action.layers:
        for strip in layer.strips:
            channelbag = strip.channelbag(slot) if hasattr(strip, "channelbag") else None
            if channelbag is not None:
                curves.extend(channelbag.fcurves)
    return curves


class FCurveWriter:
    """Creates F-curves in a fresh action, hiding the legacy/slotted difference.

    ``FCurveWriter(name)`` makes a new action; ``.new(data_path, index, group)`` returns a new
    F-curve; ``.assign(obj)`` makes the action (and its slot) the one animating ``obj``.
    """

    def __init__(self, name: str):
        self.action = bpy.data.actions.new(name)
        self.slot = None
        self._groups: dict[str, object] = {}
        if HAS_SLOTTED_ACTIONS:
            self.slot = self.action.slots.new("OBJECT", SLOT_NAME)
            if ENSURE_CHANNELBAG is not None:   # 5.0+
                self._container = ENSURE_CHANNELBAG(self.action, self.slot)
            else:                               # 4.4/4.5: the same steps by hand
                layer = self.action.layers.new("Layer")
                strip = layer.strips.new(type="KEYFRAME")
                self._container = strip.channelbag(self.slot, ensure=True)
        else:
            self.action.id_root = "OBJECT"
            self._container = self.action.fcurves

    def new(self, data_path: str, index: int, group: str):
        fcurves = self._container.fcurves if HAS_SLOTTED_ACTIONS else self._container
        if not HAS_SLOTTED_ACTIONS:
            return fcurves.new(data_path, index=index, action_group=group)
        try:  # 5.0
            return fcurves.new(data_path, index=index, group_name=group)
        except TypeError:  # 4.4/4.5: no group argument
            fc = fcurves.new(data_path, index=index)
            groups = getattr(self._container, "groups", None)
            if groups is not None:
                grp = self._groups.get(group)
                if grp is None:
                    grp = groups.new(group)
                    self._groups[group] = grp
                fc.group = grp
            return fc

    def assign(self, obj) -> None:
        if obj.animation_data is None:
            obj.animation_data_create()
        obj.animation_data.action = self.action
        if HAS_SLOTTED_ACTIONS:
            obj.animation_data.action_slot = self.slot


def interpolation_value(name: str) -> int:
    """The integer RNA value of keyframe interpolation ``name`` (for ``foreach_set``)."""
    items = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items
    try:
        return int(items[name].value)
    except KeyError:
        valid = ", ".join(i.identifier for i in items)
        raise ValueError(f"Unknown keyframe interpolation {name!r}; use one of {valid}") from None


#: Whether ``UILayout.prop`` takes ``placeholder=`` (Blender 4.1+; every supported version has it).
PROP_HAS_PLACEHOLDER: bool = "placeholder" in bpy.types.UILayout.bl_rna.functions["prop"].parameters.keys()


def prop_with_placeholder(layout, data, prop: str, placeholder: str, **kwargs):
    """``layout.prop(data, prop, placeholder=..., **kwargs)``; without the hint where this Blender lacks it."""
    if PROP_HAS_PLACEHOLDER:
        kwargs["placeholder"] = placeholder
    return layout.prop(data, prop, **kwargs)


def stored_property(id_block, name: str):
    """The stored value of the ``bpy.props`` property ``name`` on ``id_block`` as ID properties (a group
    for a PointerProperty), whether or not the add-on that defines it is registered (e.g. the command
    line reading a .blend saved from the panel); ``None`` if never set. Blender 5.0 moved these
    "system" properties out of ``id_block[...]`` into ``id_block.bl_system_properties_get()``."""
    getter = getattr(id_block, "bl_system_properties_get", None)
    group = getter() if getter is not None else id_block
    return group.get(name) if group is not None else None
