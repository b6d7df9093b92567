"""The "Rig Mapping" sub-panel: what MotionReFit made of the active armature, and a bone picker for
every joint detection left open.

* The header line is :func:`.rig_support.rig_support`'s answer (the same the Edit button's poll and
  the command line give): "Mixamo: 22/22 joints", "SMPL-X rig", or why the rig cannot be edited.
* **Map Joints** stores one row per SMPL-X body joint (and the index/ring knuckles) on the
  armature data (``Armature.motionrefit_rig_mapping``, saved with the .blend), filled with what
  detection found; the rows still missing a bone are listed with a bone picker (``prop_search``
  over the armature's bones), **Show All** lists every row. A row's bone overrides detection; an
  empty row leaves detection's. Edit (and ``edit shot.blend`` on the command line) use the stored
  mapping (:func:`.rig_support.humanoid_match`).
* **Save Preset** writes the mapping as a rig map JSON file (the format of ``rigmaps/*.json``;
  default folder: :func:`preset_folder`, the user's config folder), which ``--rig-map FILE``, a
  batch job's ``"rig_map"`` key and **Load Preset** (on another rig with the same bone names) read.
"""
from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import BoolProperty, CollectionProperty, PointerProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..core.rigmap import BODY_JOINTS, FINGER_JOINTS, RigMapError, detect_rig_map, load_rig_map, save_rig_map
from .operators import active_armature
from .rig_support import MAPPING_PROPERTY, humanoid_match, rig_support

#: The joints the panel offers: the 22 body joints, then the knuckles that place the hands.
MAPPED_JOINTS = BODY_JOINTS + FINGER_JOINTS


class MOTIONREFIT_PG_joint_bone(bpy.types.PropertyGroup):
    """One joint of the user's mapping (no methods or update callbacks: see props.py)."""

    joint: StringProperty(name="Joint", default="", description="SMPL-X joint name")
    bone: StringProperty(name="Bone", default="", description="The armature's bone that plays this joint "
                         "(empty: what detection found)")


class MOTIONREFIT_PG_rig_mapping(bpy.types.PropertyGroup):
    """The user's joint -> bone mapping of one armature."""

    joints: CollectionProperty(type=MOTIONREFIT_PG_joint_bone, name="Joints",
                               description="One row per SMPL-X joint: the bone that plays it")
    show_all: BoolProperty(name="Show All", default=False,
                           description="List every joint, not only those without a bone")


def preset_folder(create: bool = True) -> Path:
    """Where rig map presets are saved by default: ``<Blender config>/motionrefit/rig_maps``."""
    return Path(bpy.utils.user_resource("CONFIG", path="motionrefit/rig_maps", create=create))


def _joint_label(joint: str) -> str:
    return joint.replace("_", " ").capitalize()


def store_mapping(obj, bones: dict) -> None:
    """Replace the armature's stored mapping with one row per :data:`MAPPED_JOINTS` (``bones``:
    joint -> bone; joints it lacks get an empty row)."""
    rows = getattr(obj.data, MAPPING_PROPERTY).joints
    rows.clear()
    for joint in MAPPED_JOINTS:
        row = rows.add()
        row.joint, row.bone = joint, bones.get(joint, "")


def _armature(context, operator):
    obj = active_armature(context)
    if obj is None:
        operator.report({"ERROR"}, "Select an armature first")
    return obj


class MOTIONREFIT_OT_rig_mapping_edit(bpy.types.Operator):
    """Store a joint -> bone row for every joint, filled with what detection found, to complete or correct"""

    bl_idname = "motionrefit.rig_mapping_edit"
    bl_label = "Map Joints"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return active_armature(context) is not None

    def execute(self, context):
        obj = _armature(context, self)
        if obj is None:
            return {"CANCELLED"}
        match = humanoid_match(obj)
        store_mapping(obj, match.bones)
        missing = len(match.missing)
        self.report({"INFO"}, f"{missing} joints still need a bone" if missing else "Every joint has a bone")
        return {"FINISHED"}


class MOTIONREFIT_OT_rig_mapping_clear(bpy.types.Operator):
    """Forget the stored mapping of the active armature (detection alone is used again)"""

    bl_idname = "motionrefit.rig_mapping_clear"
    bl_label = "Clear Mapping"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        obj = active_armature(context)
        return obj is not None and len(getattr(obj.data, MAPPING_PROPERTY).joints) > 0

    def execute(self, context):
        obj = _armature(context, self)
        if obj is None:
            return {"CANCELLED"}
        getattr(obj.data, MAPPING_PROPERTY).joints.clear()
        return {"FINISHED"}


class MOTIONREFIT_OT_rig_mapping_save(bpy.types.Operator, ExportHelper):
    """Save the active armature's joint -> bone mapping as a rig map preset (JSON, like rigmaps/*.json)"""

    bl_idname = "motionrefit.rig_mapping_save"
    bl_label = "Save Rig Map Preset"
    bl_options = {"REGISTER"}

    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"}, description="Show only rig map files")

    @classmethod
    def poll(cls, context):
        obj = active_armature(context)
        if obj is None:
            cls.poll_message_set("Select an armature")
            return False
        return True

    def invoke(self, context, event):
        obj = active_armature(context)
        if not self.filepath and obj is not None:
            self.filepath = str(preset_folder() / f"{bpy.path.clean_name(obj.name)}.json")
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        obj = _armature(context, self)
        if obj is None:
            return {"CANCELLED"}
        if not self.filepath:
            self.report({"ERROR"}, "Choose a file name ending in .json")
            return {"CANCELLED"}
        path = Path(bpy.path.abspath(self.filepath))
        if path.suffix.lower() != ".json":
            path = path.with_name(path.name + ".json")
        match = humanoid_match(obj)
        if not match.bones:
            self.report({"ERROR"}, f"'{obj.name}' has no joint mapped to a bone yet: nothing to save")
            return {"CANCELLED"}
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            save_rig_map(match.bones, path, label=f"{obj.name} (saved from {match.rig_map.label})",
                         rest_hand_frames=match.rig_map.rest_hand_frames)
        except (OSError, RigMapError) as exc:
            self.report({"ERROR"}, f"Could not save the preset: {exc}")
            return {"CANCELLED"}
        note = f"; {len(match.missing)} joints still unmapped" if match.missing else ""
        self.report({"INFO"}, f"Saved {len(match.bones)} joints to {path}{note}")
        return {"FINISHED"}


class MOTIONREFIT_OT_rig_mapping_load(bpy.types.Operator, ImportHelper):
    """Load a rig map preset (or a built-in rigmaps/*.json) onto the active armature's mapping"""

    bl_idname = "motionrefit.rig_mapping_load"
    bl_label = "Load Rig Map Preset"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"}, description="Show only rig map files")

    @classmethod
    def poll(cls, context):
        obj = active_armature(context)
        if obj is None:
            cls.poll_message_set("Select an armature")
            return False
        return True

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = str(preset_folder()) + "/"
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        obj = _armature(context, self)
        if obj is None:
            return {"CANCELLED"}
        path = Path(bpy.path.abspath(self.filepath))
        try:
            rig_map = load_rig_map(path)
        except RigMapError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        bones = obj.data.bones
        parents = {b.name: (b.parent.name if b.parent is not None else None) for b in bones}
        match = detect_rig_map(list(parents), parents, rig_map=rig_map)
        if not match.bones:
            self.report({"ERROR"}, f"{path.name}: none of its bones is in '{obj.name}' (it maps e.g. "
                        f"{', '.join(rig_map.joints.get('pelvis', ('?',))[:2])} as the pelvis)")
            return {"CANCELLED"}
        store_mapping(obj, match.bones)
        note = f"; still unmatched: {', '.join(match.missing)}" if match.missing else ""
        self.report({"WARNING" if match.missing else "INFO"},
                    f"Loaded {len(match.bones)} joints from {path.name}{note}")
        return {"FINISHED"}


class MOTIONREFIT_PT_rig_mapping(bpy.types.Panel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "MotionReFit"
    bl_label = "Rig Mapping"
    bl_parent_id = "MOTIONREFIT_PT_edit"

    @classmethod
    def poll(cls, context):
        return active_armature(context) is not None

    def draw(self, context):
        layout = self.layout
        obj = active_armature(context)
        if obj is None:
            return
        support = rig_support(obj)
        layout.label(text=support.label(), icon="CHECKMARK" if support.supported else "ERROR")
        if support.kind == "smplx" or obj.mode == "EDIT":
            return
        match = support.match
        mapping = getattr(obj.data, MAPPING_PROPERTY)
        if match is not None:
            for problem in match.problems[:3]:
                layout.label(text=problem, icon="ERROR")
        if not len(mapping.joints):
            if match is not None and match.missing:
                layout.label(text="Unmatched: " + ", ".join(match.missing[:6])
                             + (", ..." if len(match.missing) > 6 else ""))
            layout.operator("motionrefit.rig_mapping_edit",
                            text="Map Missing Joints" if match is not None and match.missing else "Edit Mapping",
                            icon="BONE_DATA")
        else:
            layout.prop(mapping, "show_all")
            missing = set(match.missing) if match is not None else set()
            col = layout.column(align=True)
            shown = 0
            for row in mapping.joints:
                unset = row.joint in missing or (row.bone and row.bone not in obj.data.bones)
                if mapping.show_all or unset:
                    col.prop_search(row, "bone", obj.data, "bones", text=_joint_label(row.joint),
                                    icon="ERROR" if unset else "BONE_DATA")
                    shown += 1
            if not shown:
                col.label(text="Every joint has a bone", icon="CHECKMARK")
            layout.operator("motionrefit.rig_mapping_clear", icon="X")
        row = layout.row(align=True)
        row.operator("motionrefit.rig_mapping_load", text="Load Preset", icon="IMPORT")
        row.operator("motionrefit.rig_mapping_save", text="Save Preset", icon="EXPORT")


CLASSES = (MOTIONREFIT_PG_joint_bone, MOTIONREFIT_PG_rig_mapping, MOTIONREFIT_OT_rig_mapping_edit,
           MOTIONREFIT_OT_rig_mapping_clear, MOTIONREFIT_OT_rig_mapping_save, MOTIONREFIT_OT_rig_mapping_load,
           MOTIONREFIT_PT_rig_mapping)


def register_properties() -> None:
    setattr(bpy.types.Armature, MAPPING_PROPERTY, PointerProperty(type=MOTIONREFIT_PG_rig_mapping))


def unregister_properties() -> None:
    delattr(bpy.types.Armature, MAPPING_PROPERTY)
