"""Edit jobs for the command line and the batch runner: inputs read, one :class:`EditSettings` per job,
outputs written (the ``.blend`` writer in the Blender layer, the others from :mod:`io.formats`).

:mod:`motionrefit_addon.cli` (``edit``, ``demo``) and :mod:`motionrefit_addon.batch` (``batch``, worker
processes, clusters) both build their jobs here, so neither imports the other's internals.
"""
from __future__ import annotations

import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from .core.errors import Cancelled, EditError, InstructionError, SettingsError
from .core.settings import EditSettings, check_variations
from .io.formats import WRITERS, write_clip

INPUT_SUFFIXES = (".blend", ".bvh", ".npz")
OUTPUT_SUFFIXES = (".blend",) + tuple(WRITERS)
#: Frame number of the first frame of a .bvh/.npz input (as Blender's importers place it).
FIRST_FILE_FRAME = 1
#: Edit settings: batch key -> (EditSettings field, command-line option).
SETTING_OPTIONS = {"frames": ("frames", "--frames"), "seed": ("seed", "--seed"), "steps": ("steps", "--steps"),
                   "guidance": ("guidance", "--guidance"), "root_guidance": ("root_guidance", "--root-guidance"),
                   "coordinator": ("coordinator_strength", "--coordinator"),
                   "clean_feet": ("clean_feet", "--no-clean-feet"),
                   "keep_root_path": ("keep_root_path", "--keep-root-path"),
                   "key_tolerance": ("key_tolerance_deg", "--key-tolerance"),
                   "key_tolerance_cm": ("key_tolerance_cm", "--key-tolerance-cm"),
                   "affect": ("affect", "--affect")}
#: Batch keys that are not edit settings: the files and where in them.
FILE_KEYS = ("input", "instruction", "output", "object", "action", "in_place", "rig_map")
#: Batch keys of the run itself: ``variations`` (``--variations``), candidates sampled in one batched run.
RUN_KEYS = ("variations",)
JOB_KEYS = frozenset(FILE_KEYS) | frozenset(SETTING_OPTIONS) | frozenset(RUN_KEYS)


class UsageError(Exception):
    """A problem with the arguments (exit code 2)."""


class CliError(Exception):
    """A problem with a file or the edit (exit code 1)."""


# ----------------------------------------------------------------------------------------------
def parse_frames(text: str | Sequence[int] | None):
    """``"A:B"`` (or ``"A..B"``) -> ``(A, B)``, inclusive frame numbers; ``None`` and pairs such as a batch
    file's ``[A, B]`` pass through (:class:`EditSettings` checks them)."""
    if text is None or not isinstance(text, str):
        return text
    parts = text.replace("..", ":").split(":")
    if len(parts) != 2:
        raise UsageError(f"--frames must look like FIRST:LAST (e.g. 20:80), got {text!r}")
    try:
        return int(parts[0]), int(parts[1])
    except ValueError:
        raise UsageError(f"--frames needs whole frame numbers FIRST:LAST, got {text!r}") from None


def build_settings(editor, values: dict, *, batch: bool = False) -> EditSettings:
    """One :class:`EditSettings` from the weights' defaults (``editor.settings``; ``editor=None``: the
    fallback defaults, for checking a job before any weights are loaded) and ``values`` (batch keys,
    :data:`SETTING_OPTIONS`; ``None`` = the default). A bad value is a :class:`UsageError` naming the option
    (``--guidance``) or, with ``batch``, the job file's key (``"guidance"``)."""
    fields = {}
    names = {}
    for key, value in values.items():
        name, option = SETTING_OPTIONS[key]
        fields[name] = parse_frames(value) if key == "frames" else value
        names[name] = f'"{key}"' if batch else option
    try:
        return editor.settings(**fields) if editor is not None else EditSettings.from_defaults(None, **fields)
    except SettingsError as exc:
        raise UsageError(f"{names.get(exc.name, exc.name)}: {exc}") from None


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------
def _suffix(path: str | Path) -> str:
    return Path(path).suffix.lower()


def _need_bpy(what: str):
    try:
        import bpy  # noqa: F401
    except ImportError:
        raise CliError(f"{what} needs Blender's Python module: run inside Blender (`blender -b --command "
                       f"motionrefit ...`) or `pip install bpy` (see requirements/dev.txt)") from None
    from .blender import blend_io
    return blend_io


def load_bvh_clip(path: str | Path, rig_map: str | None = "auto"):
    """A Clip from a BVH: SMPL-X-tree BVHs directly, any other humanoid skeleton through the rig
    maps (``rig_map``: ``"auto"``, a family name or a map file; see ``io/humanoid_bvh.py``)."""
    return load_bvh(path, rig_map)[0]


def load_bvh(path: str | Path, rig_map: str | None = "auto", *, own_skeleton: bool = False):
    """``(clip, retarget state or None, BvhMotion)`` of a BVH (see :func:`load_bvh_clip`). With
    ``own_skeleton`` (a .bvh output on the input's own hierarchy) a humanoid that is not on the SMPL-X
    tree is always retargeted on its own proportions, so the state that writes it back exists (a Bandai
    file then skips the dataset's own loader onto the neutral skeleton)."""
    from .io.bvh import BvhError, bvh_to_clip, read_bvh

    motion = read_bvh(path)
    state = None
    if "pelvis" in motion.names and rig_map in (None, "auto"):
        clip = bvh_to_clip(motion)
    else:
        from .core.rigmap import RigMapError
        from .io.humanoid_bvh import load_humanoid_bvh
        try:
            clip, state, _ = load_humanoid_bvh(path, rig_map, motion=motion, generic=own_skeleton)
        except RigMapError as exc:
            from .io.bandai import BANDAI_TO_SMPLX
            missing = list(dict.fromkeys(n for names in BANDAI_TO_SMPLX.values() for n in names
                                         if n not in motion.names))
            shown = ", ".join(motion.names[:8]) + (", ..." if motion.num_joints > 8 else "")
            raise BvhError(f"{path}: this BVH skeleton ({motion.num_joints} joints: {shown}) is neither the SMPL-X "
                           f"tree (no 'pelvis' joint) nor the Bandai Namco one (no {', '.join(missing[:4])}"
                           f"{', ...' if len(missing) > 4 else ''}) nor another humanoid the rig maps know "
                           f"({exc}); or retarget it onto an SMPL-X armature in Blender and edit that .blend, or "
                           "export it as a BVH with SMPL-X joint names") from exc
    # BVH stores the frame time with a few decimals (0.03333333 s): snap to the whole rate it means
    fps = round(clip.fps) if abs(clip.fps - round(clip.fps)) < 1e-3 * clip.fps else clip.fps
    clip = clip.with_(fps=float(fps), start_frame=FIRST_FILE_FRAME, meta={**clip.meta, "name": Path(path).stem})
    return clip, state, motion


@dataclass
class Loaded:
    clip: Any
    kind: str                     # "blend" | "bvh" | "npz"
    name: str                     # the source action's (or file's) name
    obj_name: str | None = None
    action_name: str | None = None
    rig_map: str | None = "auto"  # how a non-SMPL-X armature or BVH was mapped (written back the same way)
    rig_state: Any = None         # a non-SMPL-X BVH's Retarget (a .bvh output goes on its own hierarchy)
    bvh: Any = None               # ... and its BvhMotion


def load_input(path: str | Path, object_name: str | None = None, action_name: str | None = None,
               rig_map: str | None = "auto", *, own_skeleton: bool = False) -> Loaded:
    """Read an input file; ``own_skeleton``: a .bvh input that is not on the SMPL-X tree keeps what writes
    the edit back on its own hierarchy (:func:`load_bvh`)."""
    path = Path(path)
    kind = _suffix(path)
    if kind not in INPUT_SUFFIXES:
        raise UsageError(f"input {path.name!r}: unsupported type; use one of {', '.join(INPUT_SUFFIXES)}")
    if not path.is_file():
        raise CliError(f"{path}: no such file")
    if kind != ".blend" and (object_name or action_name):
        raise UsageError("--object/--action only apply to .blend inputs")
    if kind == ".bvh":
        clip, state, motion = load_bvh(path, rig_map, own_skeleton=own_skeleton)
        return Loaded(clip, "bvh", path.stem, rig_map=rig_map, rig_state=state, bvh=motion if state else None)
    if kind == ".npz":
        from .io.npz import read_npz
        return Loaded(read_npz(path).with_(start_frame=FIRST_FILE_FRAME), "npz", path.stem)
    blend_io = _need_bpy("reading .blend files")
    blend_io.open_blend(path)
    obj, action, clip = blend_io.read_blend_clip(object_name, action_name, rig_map)
    return Loaded(clip.with_(meta={**clip.meta, "name": action.name}), "blend", action.name, obj.name, action.name,
                  rig_map)


def write_output(loaded: Loaded, edited, output: str | Path) -> Path:
    """Write ``edited`` (an engine result) to ``output`` by its extension (atomically)."""
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    kind = _suffix(output)
    if kind == ".blend":
        blend_io = _need_bpy("writing .blend files")
        from .blender.edited_action import write_edited_action
        obj, source = _blend_target(loaded, blend_io)
        write_edited_action(obj, source, edited, rig_map=_blend_rig_map(loaded))
        return blend_io.save_blend_atomic(output)
    if kind not in WRITERS:
        raise UsageError(f"output {output.name!r}: unsupported type; use one of {', '.join(OUTPUT_SUFFIXES)}")
    if kind == ".bvh" and loaded.rig_state is not None:  # a humanoid BVH: back on its own skeleton
        from .io.humanoid_bvh import write_rig_bvh
        return write_rig_bvh(loaded.bvh, loaded.rig_state, edited, output)
    name = f"{loaded.name} | {' '.join(str(edited.meta.get('instruction', '')).split())}"
    return write_clip(edited.with_(meta={**edited.meta, "name": name}), output)


def variation_outputs(output: str | Path, count: int) -> list[Path]:
    """The files a job with ``count`` variations writes: ``output`` itself for one, and for a ``.blend`` (all
    the variations' actions go into that one file, where the panel lists them); else ``STEM_v1.EXT`` ..
    ``STEM_vN.EXT`` next to ``output``."""
    output = Path(output)
    if count == 1 or _suffix(output) == ".blend":
        return [output]
    return [output.with_name(f"{output.stem}_v{k}{output.suffix}") for k in range(1, count + 1)]


def write_variations(loaded: Loaded, results: list, output: str | Path) -> list[Path]:
    """Write the results of one variations run (:meth:`core.engine.Editor.edit_variations`) to the files of
    :func:`variation_outputs`: one ``.blend`` with an action per variation, or one file per variation."""
    output = Path(output)
    if len(results) == 1:
        return [write_output(loaded, results[0], output)]
    if _suffix(output) == ".blend":
        output.parent.mkdir(parents=True, exist_ok=True)
        blend_io = _need_bpy("writing .blend files")
        from .blender.edited_action import write_edited_actions
        obj, source = _blend_target(loaded, blend_io)
        write_edited_actions(obj, source, results, rig_map=_blend_rig_map(loaded))
        return [blend_io.save_blend_atomic(output)]
    return [write_output(loaded, r, path) for r, path in zip(results, variation_outputs(output, len(results)))]


def _blend_rig_map(loaded: Loaded):
    """How a .blend input's armature was mapped (written back the same way); ``None`` for file inputs, which
    are keyed on the neutral rig."""
    return loaded.rig_map if loaded.kind == "blend" else None


def _blend_target(loaded: Loaded, blend_io):
    """The armature and source action a .blend output keys its edit on (a file input gets the neutral rig)."""
    import bpy
    if loaded.kind == "blend":
        return bpy.data.objects[loaded.obj_name], bpy.data.actions.get(loaded.action_name)
    return blend_io.build_rig_file(loaded.clip, loaded.name)


# ----------------------------------------------------------------------------------------------
# Edit jobs (shared by `edit` and `batch`)
# ----------------------------------------------------------------------------------------------
@dataclass
class Job:
    input: Path
    instruction: str
    output: Path
    settings: EditSettings
    object: str | None = None
    action: str | None = None
    in_place: bool = False
    rig_map: str = "auto"         # bone map for a non-SMPL-X .bvh or .blend input (see check_rig_map)
    variations: int = 1           # candidates sampled in one batched run (seeds seed .. seed + N - 1)

    @property
    def outputs(self) -> list[Path]:
        """Every file this job writes (:func:`variation_outputs`)."""
        return variation_outputs(self.output, self.variations)


@dataclass
class JobResult:
    job: Job | None
    ok: bool
    seconds: float
    message: str
    stats: dict = field(default_factory=dict)


def make_job(input: str | Path, instruction: str, output: str | Path | None, settings: EditSettings, *,
             object=None, action=None, in_place=False, base: Path | None = None, rig_map: str | None = "auto",
             variations=1) -> Job:
    """Check one job's files, instruction and number of ``variations`` (raises :class:`UsageError`);
    ``settings`` is already built (:func:`build_settings`)."""
    from .core.engine import check_instruction

    def resolve(p):
        p = Path(os.path.expanduser(str(p)))
        return p if p.is_absolute() or base is None else base / p

    try:
        instruction = check_instruction(instruction)
    except InstructionError as exc:
        raise UsageError(str(exc)) from None
    if not isinstance(input, (str, os.PathLike)):
        raise UsageError(f"the input must be a file path, got {type(input).__name__} {input!r}")
    if not isinstance(in_place, bool):
        raise UsageError(f"in_place must be true or false, got {in_place!r}")
    try:
        variations = check_variations(variations)
        if variations > 1:
            settings.variation(variations - 1)     # the seeds seed .. seed + N - 1 must all be valid
    except SettingsError as exc:
        raise UsageError(str(exc)) from None
    src = resolve(input)
    if _suffix(src) not in INPUT_SUFFIXES:
        raise UsageError(f"input {src.name!r}: unsupported type; use one of {', '.join(INPUT_SUFFIXES)}")
    if in_place:
        if _suffix(src) != ".blend":
            raise UsageError("--in-place only works for .blend inputs")
        dst = src if output is None else resolve(output)
        if dst.resolve() != src.resolve():
            raise UsageError("--in-place writes into the input .blend: leave out -o (or give the input path)")
    else:
        if output is None:
            raise UsageError("give an output file with -o OUTPUT (or --in-place for a .blend input)")
        dst = resolve(output)
        if dst.resolve() == src.resolve():
            raise UsageError(f"the output {dst} is the input: add --in-place to overwrite it, or choose another -o")
    if _suffix(dst) not in OUTPUT_SUFFIXES:
        raise UsageError(f"output {dst.name!r}: unsupported type; use one of {', '.join(OUTPUT_SUFFIXES)}")
    if _suffix(src) != ".blend" and (object or action):
        raise UsageError("--object/--action only apply to .blend inputs")
    rig_map = check_rig_map(rig_map, resolve)
    return Job(src, instruction, dst, settings, object, action, in_place, rig_map, variations)


def check_rig_map(rig_map, resolve=lambda p: Path(p)) -> str:
    """``rig_map`` (``--rig-map``, a batch job's ``"rig_map"``) checked: ``"auto"`` (also for ``None``), a
    built-in family name, or a rig map JSON file (resolved with ``resolve``; it must exist and parse)."""
    from .core.rigmap import RigMapError, builtin_maps, load_rig_map
    if rig_map in (None, "", "auto"):
        return "auto"
    if not isinstance(rig_map, (str, os.PathLike)):
        raise UsageError(f"rig_map must be \"auto\", a rig family or a JSON file, got {rig_map!r}")
    families = [m.family for m in builtin_maps()]
    if str(rig_map) in families:
        return str(rig_map)
    path = resolve(rig_map)
    if not Path(path).is_file():
        raise UsageError(f"rig map {str(rig_map)!r}: no such file, and not a rig family ({', '.join(families)}, "
                         "or auto)")
    try:
        load_rig_map(path)
    except RigMapError as exc:
        raise UsageError(str(exc)) from None
    return str(path)


def _progress_printer(label: str, quiet: bool):
    if quiet:
        return None
    state = {"last": -1}

    def show(fraction: float, stage: str) -> None:
        pct = int(fraction * 100) // 10 * 10
        if pct != state["last"]:
            state["last"] = pct
            print(f"  {label}: {pct:3d}% {stage}", file=sys.stderr, flush=True)
    return show


def run_job(job: Job, editor, quiet: bool = False) -> JobResult:
    """Run one edit job with ``editor`` (:func:`core.engine.get_editor`); never raises for expected
    failures (returns ``ok=False`` with the message)."""
    t0 = time.perf_counter()
    try:
        loaded = load_input(job.input, job.object, job.action, job.rig_map,
                            own_skeleton=_suffix(job.output) == ".bvh")
        show = _progress_printer(job.input.name, quiet)
        if job.variations == 1:
            results = [editor.edit(loaded.clip, job.instruction, job.settings, progress=show)]
        else:
            results = editor.edit_variations(loaded.clip, job.instruction, job.settings, job.variations,
                                             progress=show)
        stats = editor.stats.as_dict()
        replaced = any(p.exists() for p in job.outputs) and not job.in_place
        outs = write_variations(loaded, results, job.output)
        edited = results[0]
        what = (f"{edited.num_frames} frames at {edited.fps:g} fps" if len(results) == 1 else
                f"{len(results)} variations, seeds {job.settings.seed}..{job.settings.seed + len(results) - 1}, "
                f"{edited.num_frames} frames at {edited.fps:g} fps")
        return JobResult(job, True, time.perf_counter() - t0,
                         f"wrote {', '.join(str(o) for o in outs)} ({what}"
                         f"{'; replaced the file that was there' if replaced else ''})", stats)
    except (EditError, Cancelled, CliError, UsageError, FileNotFoundError, ValueError, OSError) as exc:
        return JobResult(job, False, time.perf_counter() - t0, _one_line(exc))
    except Exception as exc:  # an unexpected bug: report it with the traceback, keep the batch going
        traceback.print_exc(file=sys.stderr)
        return JobResult(job, False, time.perf_counter() - t0, f"unexpected {type(exc).__name__}: {_one_line(exc)}")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__
