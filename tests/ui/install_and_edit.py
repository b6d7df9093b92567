"""Install the built extension zip into a fresh Blender user folder and run one edit through it.

``python tests/ui/install_and_edit.py EXTENSION.zip WEIGHTS_DIR`` (run by ``test_extension.py`` in a
subprocess, so the installed copy never meets the repository's ``motionrefit_addon`` in one Blender).
Prints one JSON line with what it found; exits non-zero on failure.

The edit runs with onnxruntime's and tokenizers' declared-but-unneeded dependencies (``protobuf``,
``packaging``, ``flatbuffers``, ``huggingface_hub``, none of them bundled) made unimportable, which shows
that the bundled wheels alone run inference, whatever else this Python has installed.
"""
from __future__ import annotations

import glob
import importlib.abc
import json
import os
import sys
import tempfile

#: Top-level modules the extension must run without (not bundled; see tools/build_extension.py).
UNNEEDED = ("flatbuffers", "google.protobuf", "huggingface_hub", "packaging")


class _Unimportable(importlib.abc.MetaPathFinder):
    """Refuses :data:`UNNEEDED` (and their submodules), as if they were not installed."""

    def find_spec(self, fullname, path=None, target=None):
        if any(fullname == m or fullname.startswith(m + ".") for m in UNNEEDED):
            raise ModuleNotFoundError(f"No module named {fullname!r} (made unimportable by install_and_edit.py)")
        return None


def _make_unneeded_unimportable() -> list[str]:
    for name in [n for n in sys.modules if any(n == m or n.startswith(m + ".") for m in UNNEEDED)]:
        del sys.modules[name]
    sys.meta_path.insert(0, _Unimportable())
    refused = []
    for name in UNNEEDED:
        try:
            __import__(name)
        except ModuleNotFoundError:
            refused.append(name)
    return refused


def main(zip_path: str, weights_dir: str) -> int:
    os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp(prefix="motionrefit-install-")
    import bpy
    import numpy as np

    result = {"blender": bpy.app.version_string}
    bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    module_name = "bl_ext.user_default.motionrefit"
    addon = sys.modules.get(module_name)
    result["module"] = getattr(addon, "__name__", None)
    result["enabled"] = module_name in bpy.context.preferences.addons
    result["registered"] = hasattr(bpy.types.Scene, "motionrefit")
    if addon is None:   # the operator reports refusals (version range, Python, platform) without raising
        print("RESULT " + json.dumps(result))
        print(f"error: Blender {bpy.app.version_string} did not install {zip_path} (its message is above)")
        return 1
    # Blender proper puts the extensions' wheel folder before its own site-packages; the bpy module
    # appends it after the venv's. Put it first, as in Blender, so the edit runs on the bundled wheels.
    wheel_dir = os.path.join(bpy.utils.user_resource("EXTENSIONS"), ".local", "lib",
                             f"python{sys.version_info[0]}.{sys.version_info[1]}", "site-packages")
    result["bundled_wheels"] = sorted(n for n in os.listdir(wheel_dir) if n.endswith(".dist-info"))
    result["onnxruntime_wheel_tags"] = [
        line.split(":", 1)[1].strip()
        for wheel_meta in glob.glob(os.path.join(wheel_dir, "onnxruntime-*.dist-info", "WHEEL"))
        for line in open(wheel_meta, encoding="utf-8") if line.startswith("Tag:")]
    result["unimportable"] = _make_unneeded_unimportable()
    assert "onnxruntime" not in sys.modules, "onnxruntime was imported before the wheels were installed"
    sys.path.remove(wheel_dir)
    sys.path.insert(0, wheel_dir)
    result["wheel_dir"] = wheel_dir
    import onnxruntime
    import tokenizers
    result["onnxruntime_from"] = onnxruntime.__file__
    result["tokenizers_from"] = tokenizers.__file__
    result["extensions_dir"] = bpy.utils.user_resource("EXTENSIONS")

    neutral_rig = sys.modules[module_name + ".blender.neutral_rig"] if (
        module_name + ".blender.neutral_rig") in sys.modules else __import__(
        module_name + ".blender.neutral_rig", fromlist=["create_neutral_rig"])
    action_io = __import__(module_name + ".blender.action_io", fromlist=["write_action"])
    clip_mod = __import__(module_name + ".core.clip", fromlist=["Clip"])
    quat = __import__(module_name + ".core.quaternion", fromlist=["from_axis_angle"])
    skeleton = __import__(module_name + ".core.skeleton", fromlist=["neutral_skeleton"])

    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps = 30
    obj = neutral_rig.create_neutral_rig(scene)
    rng = np.random.default_rng(0)
    sk = skeleton.neutral_skeleton()
    frames = 50
    rot = quat.from_axis_angle(rng.normal(size=(frames, 55, 3)) * 0.1)
    root = sk.offsets[0] + np.cumsum(rng.normal(size=(frames, 3)) * 0.01, axis=0)
    action_io.write_action(obj, clip_mod.Clip(30.0, sk, rot, root, start_frame=1), "Walk")
    bpy.context.view_layer.objects.active = obj
    scene.motionrefit.instruction = "wave with the right hand"
    status = bpy.ops.motionrefit.edit(weights_folder=weights_dir)
    result["edit"] = sorted(status)
    result["assigned"] = obj.animation_data.action.name
    result["instruction"] = obj.animation_data.action["motionrefit"]["instruction"]
    result["operator_module"] = bpy.types.MOTIONREFIT_OT_edit.__module__
    result["cli_command_registered"] = bool(sys.modules[module_name + ".blender.cli_command"]._handles)
    # The add-on preference "Model Folder" is used when the operator is given none.
    bpy.context.preferences.addons[module_name].preferences.weights_folder = weights_dir
    scene.motionrefit.instruction = "kick"
    result["edit_with_preferences"] = sorted(bpy.ops.motionrefit.edit())
    result["assigned_after_second_edit"] = obj.animation_data.action.name
    examples = __import__(module_name + ".blender.examples", fromlist=["recent_instructions"])
    result["recent"] = examples.recent_instructions()          # kept in the extension's own user folder
    result["recent_file"] = str(examples.recent_file())
    result["extension_user_dir"] = bpy.utils.extension_path_user(module_name, path="")
    result["example_groups"] = [kind for kind, _label, _examples in examples.example_groups()]
    cli_command = sys.modules[module_name + ".blender.cli_command"]
    result["cli_help_exit"] = cli_command.motionrefit_command(["--help"])
    import addon_utils
    addon_utils.disable(module_name, default_set=True)
    result["unregistered_on_disable"] = not hasattr(bpy.types.Scene, "motionrefit") and not cli_command._handles
    print("RESULT " + json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
