"""The MotionReFit command line: one entry point, :func:`run`, behind three doors.

* ``python -m motionrefit_addon SUBCOMMAND ...`` (with the PyPI ``bpy`` module for .blend files);
* ``blender -b --command motionrefit SUBCOMMAND ...`` (the extension registers :func:`run` with
  ``bpy.utils.register_cli_command``; see ``blender/cli_command.py``);
* Python: ``from motionrefit_addon.cli import run; run(["edit", ...])``.

Subcommands (``--help`` on each)::

    edit INPUT --instruction TEXT -o OUTPUT [--frames A:B] [--seed N] [--steps N] [--guidance W]
         [--root-guidance W] [--coordinator L] [--object NAME] [--action NAME] [--in-place] [--no-clean-feet]
         [--keep-root-path] [--weights DIR] [--rig-map FILE|auto|FAMILY]
    batch JOBS.json [--workers N | --cluster ADDRESS] [--skip-existing] [--part K/N] [--weights DIR]
    export-usd INPUT.blend -o OUT.usda [--object NAME] [--action NAME]
    import-bvh IN.bvh -o OUT.blend [--rig-map FILE|auto|FAMILY]
    demo --out DIR [--seconds S] [--instruction TEXT] [--steps N] [--weights DIR]

The edit settings of ``edit``, ``batch`` and ``demo`` become one
:class:`~motionrefit_addon.core.settings.EditSettings` per edit, on the weights manifest's defaults
(:data:`SETTING_OPTIONS` maps the options and batch keys to its fields); a bad value is an argument error
(exit code 2 for ``edit``) naming the option. The speed benchmark is ``tools/bench.py`` (``make bench``).

Inputs: ``.blend`` (the named or only SMPL-X armature and its assigned or named action), ``.bvh``
(a BVH on the SMPL-X tree, e.g. written by this tool, reads back directly; any other humanoid
skeleton -- Bandai Namco, CMU, Mixamo, Unreal names, ... -- is retargeted through the rig maps,
``--rig-map``) or ``.npz`` (AMASS-style SMPL-X); frames of .bvh and
.npz inputs are numbered from 1, as Blender's importers place them. Outputs by
extension: ``.blend`` (the edited action added next to the source; an input .blend is never
overwritten unless ``--in-place``), and the writers of :data:`motionrefit_addon.io.formats.WRITERS`
(``.usd/.usda/.usdc``, ``.bvh``, ``.npz``). Every output is written to a temporary file and moved into place. Exit codes: 0 success, 1 the edit or a file
failed (message on stderr), 2 bad arguments, 130 interrupted (Ctrl+C).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from .core.errors import Cancelled, EditError, InstructionError, SettingsError
from .core.settings import EditSettings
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
                   "keep_root_path": ("keep_root_path", "--keep-root-path")}
#: Batch keys that are not edit settings: the files and where in them.
FILE_KEYS = ("input", "instruction", "output", "object", "action", "in_place")
JOB_KEYS = frozenset(FILE_KEYS) | frozenset(SETTING_OPTIONS)
#: Options whose value may start with "-" (``--frames -50:-10``, ``--coordinator -1e9``): argparse would
#: take such a value for an option; the command line joins them (``--frames=-50:-10``) before parsing.
_NEGATIVE_VALUE_OPTIONS = ("--frames", "--seed", "--steps", "--guidance", "--root-guidance", "--coordinator")


class UsageError(Exception):
    """A problem with the arguments (exit code 2)."""


class CliError(Exception):
    """A problem with a file or the edit (exit code 1)."""


# ----------------------------------------------------------------------------------------------
# Argument parsing
# ----------------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse prints usage + message and exits 2
        self.print_usage(sys.stderr)
        raise UsageError(f"{self.prog}: error: {message}")


def _prog() -> str:
    bpy = sys.modules.get("bpy")
    if bpy is not None and getattr(getattr(bpy, "app", None), "binary_path", ""):
        return "blender --command motionrefit"
    return "python -m motionrefit_addon"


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


def _add_sampler_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="random seed (the result is deterministic for a seed)")
    p.add_argument("--steps", type=int, default=None, help="denoising steps (default: the weights' setting)")
    p.add_argument("--guidance", type=float, default=None, help="classifier-free guidance weight")
    p.add_argument("--root-guidance", type=float, default=None, metavar="W",
                   help="classifier-free guidance weight on the root (pelvis) channels (default: the weights' "
                        "setting, else the same as --guidance)")
    p.add_argument("--coordinator", type=float, default=None, metavar="L",
                   help="body-part coordinator strength (0 turns it off)")
    p.add_argument("--weights", default=None, metavar="DIR", help="weights folder (default: the shipped weights)")


def build_parser(prog: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog=prog or _prog(), description="Text-instructed editing of SMPL-X motions (MotionReFit).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("edit", help="edit one motion by a text instruction",
                       description="Edit INPUT (.blend/.bvh/.npz) by a text instruction; write OUTPUT by its extension.")
    p.add_argument("input", nargs="?", default=None,
                   help="input motion: .blend, .bvh or .npz (default inside Blender: the open .blend file)")
    p.add_argument("--instruction", "-i", required=True, help="what should change, e.g. 'raise the left arm higher'")
    p.add_argument("-o", "--output", default=None, help="output: .blend, .usd/.usda/.usdc, .bvh or .npz")
    p.add_argument("--frames", default=None, metavar="A:B", help="edit only frames A..B (inclusive; the action's frame numbers, "
                        "or 1-based for .bvh/.npz inputs)")
    p.add_argument("--object", default=None, help="armature object in the .blend (default: the only SMPL-X armature)")
    p.add_argument("--action", default=None, help="action to edit (default: the armature's assigned action)")
    p.add_argument("--in-place", action="store_true", help="write the new action into the input .blend itself")
    p.add_argument("--no-clean-feet", action="store_true", help="skip the foot-contact cleanup")
    p.add_argument("--keep-root-path", action="store_true",
                   help="keep the original's path over the ground (the edit still sets pelvis height, facing and body)")
    p.add_argument("--rig-map", default="auto", metavar="FILE|auto|FAMILY",
                   help="bone map for a .bvh input that is not on the SMPL-X tree: auto (detect by joint names; "
                        "default), a family (mixamo, unreal, cmu, bandai, ...) or a JSON map file")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    _add_sampler_options(p)

    p = sub.add_parser("batch", help="run a JSON list of edit jobs",
                       description="Run every job of JOBS.json (a list of objects with input, instruction, output "
                                   "and optional frames, seed, steps, guidance, root_guidance, coordinator, object, action, "
                                   "in_place, clean_feet, keep_root_path; or {\"defaults\": {...}, \"jobs\": [...]}). Relative paths are relative to the "
                                   "JSON file's folder; absolute paths and '..' are honoured as written (the job file is "
                                   "trusted like a shell script), and an existing output is replaced (atomically; the "
                                   "result line says so; --skip-existing keeps it). \"input\" may be a glob or a list, "
                                   "\"instruction\" and \"seed\" lists (the cross product), \"output\" a pattern with "
                                   "{stem} {name} {parent} {seed} {instruction} {index}. Jobs run on every core "
                                   "(--workers) or a Dask cluster (--cluster). A failing job is reported and the others still run.")
    p.add_argument("jobs", help="the JSON job file")
    p.add_argument("--weights", default=None, metavar="DIR", help="weights folder (default: the shipped weights)")
    p.add_argument("--quiet", "-q", action="store_true", help="only the summary table")
    from .batch import add_arguments as _add_batch_arguments
    _add_batch_arguments(p)

    p = sub.add_parser("export-usd", help="write an existing action of a .blend as UsdSkel",
                       description="Export an armature's action from INPUT.blend to a .usd/.usda/.usdc file.")
    p.add_argument("input", nargs="?", default=None, help="input .blend (default inside Blender: the open file)")
    p.add_argument("-o", "--output", required=True, help="output .usd, .usda or .usdc")
    p.add_argument("--object", default=None, help="armature object (default: the only SMPL-X armature)")
    p.add_argument("--action", default=None, action="append",
                   help="action to export (repeatable; default: the assigned action)")
    p.add_argument("--up-axis", default="Z", choices=("Y", "Z"), help="stage up axis (default Z, as Blender)")

    p = sub.add_parser("import-bvh", help="a .blend with the neutral rig animated by a BVH",
                       description="Retarget IN.bvh onto the neutral SMPL-X rig and save OUT.blend.")
    p.add_argument("input", help="input .bvh (SMPL-X tree or any humanoid skeleton the rig maps recognise)")
    p.add_argument("-o", "--output", required=True, help="output .blend")
    p.add_argument("--rig-map", default="auto", metavar="FILE|auto|FAMILY",
                   help="bone map: auto (detect by joint names; default), a family (mixamo, cmu, ...) or a JSON map file")

    p = sub.add_parser("demo", help="build a demo clip, edit it headless, write .blend + .usda",
                       description="Writes DIR/demo_source.blend, DIR/demo_edited.blend and DIR/demo_edited.usda "
                                   "from a procedural walk the project makes itself.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--seconds", type=float, default=4.0, help="length of the demo walk (default 4 s)")
    p.add_argument("--instruction", default="raise the left arm higher", help="the demo instruction")
    _add_sampler_options(p)

    return parser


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
    from .io.bvh import BvhError, bvh_to_clip, read_bvh

    motion = read_bvh(path)
    if "pelvis" in motion.names and rig_map in (None, "auto"):
        clip = bvh_to_clip(motion)
    else:
        from .core.rigmap import RigMapError
        from .io.humanoid_bvh import load_humanoid_bvh
        try:
            clip = load_humanoid_bvh(path, rig_map, motion=motion)[0]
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
    return clip.with_(fps=float(fps), start_frame=FIRST_FILE_FRAME, meta={**clip.meta, "name": Path(path).stem})


@dataclass
class Loaded:
    clip: Any
    kind: str                     # "blend" | "bvh" | "npz"
    name: str                     # the source action's (or file's) name
    obj_name: str | None = None
    action_name: str | None = None


def load_input(path: str | Path, object_name: str | None = None, action_name: str | None = None,
               rig_map: str | None = "auto") -> Loaded:
    path = Path(path)
    kind = _suffix(path)
    if kind not in INPUT_SUFFIXES:
        raise UsageError(f"input {path.name!r}: unsupported type; use one of {', '.join(INPUT_SUFFIXES)}")
    if not path.is_file():
        raise CliError(f"{path}: no such file")
    if kind != ".blend" and (object_name or action_name):
        raise UsageError("--object/--action only apply to .blend inputs")
    if kind == ".bvh":
        return Loaded(load_bvh_clip(path, rig_map), "bvh", path.stem)
    if kind == ".npz":
        from .io.npz import read_npz
        return Loaded(read_npz(path).with_(start_frame=FIRST_FILE_FRAME), "npz", path.stem)
    blend_io = _need_bpy("reading .blend files")
    blend_io.open_blend(path)
    obj, action, clip = blend_io.read_blend_clip(object_name, action_name)
    return Loaded(clip.with_(meta={**clip.meta, "name": action.name}), "blend", action.name, obj.name, action.name)


def write_output(loaded: Loaded, edited, output: str | Path) -> Path:
    """Write ``edited`` (an engine result) to ``output`` by its extension (atomically)."""
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    kind = _suffix(output)
    if kind == ".blend":
        blend_io = _need_bpy("writing .blend files")
        import bpy

        from .blender.edited_action import write_edited_action
        if loaded.kind == "blend":
            obj = bpy.data.objects[loaded.obj_name]
            source = bpy.data.actions.get(loaded.action_name)
        else:
            obj, source = blend_io.build_rig_file(loaded.clip, loaded.name)
        write_edited_action(obj, source, edited)
        return blend_io.save_blend_atomic(output)
    if kind not in WRITERS:
        raise UsageError(f"output {output.name!r}: unsupported type; use one of {', '.join(OUTPUT_SUFFIXES)}")
    name = f"{loaded.name} | {' '.join(str(edited.meta.get('instruction', '')).split())}"
    return write_clip(edited.with_(meta={**edited.meta, "name": name}), output)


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
    rig_map: str = "auto"         # bone map for a non-SMPL-X .bvh input (see load_bvh_clip)


@dataclass
class JobResult:
    job: Job | None
    ok: bool
    seconds: float
    message: str
    stats: dict = field(default_factory=dict)


def make_job(input: str | Path, instruction: str, output: str | Path | None, settings: EditSettings, *,
             object=None, action=None, in_place=False, base: Path | None = None, rig_map: str | None = "auto") -> Job:
    """Check one job's files and instruction (raises :class:`UsageError`); ``settings`` is already built
    (:func:`build_settings`)."""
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
    return Job(src, instruction, dst, settings, object, action, in_place, rig_map or "auto")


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
        loaded = load_input(job.input, job.object, job.action, job.rig_map)
        edited = editor.edit(loaded.clip, job.instruction, job.settings,
                             progress=_progress_printer(job.input.name, quiet))
        replaced = job.output.exists() and not job.in_place
        out = write_output(loaded, edited, job.output)
        stats = editor.stats.as_dict()
        return JobResult(job, True, time.perf_counter() - t0,
                         f"wrote {out} ({edited.num_frames} frames at {edited.fps:g} fps"
                         f"{'; replaced the file that was there' if replaced else ''})", stats)
    except (EditError, Cancelled, CliError, UsageError, FileNotFoundError, ValueError, OSError) as exc:
        return JobResult(job, False, time.perf_counter() - t0, _one_line(exc))
    except Exception as exc:  # an unexpected bug: report it with the traceback, keep the batch going
        traceback.print_exc(file=sys.stderr)
        return JobResult(job, False, time.perf_counter() - t0, f"unexpected {type(exc).__name__}: {_one_line(exc)}")


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


# ----------------------------------------------------------------------------------------------
# Subcommands
# ----------------------------------------------------------------------------------------------
def current_blend_file() -> str | None:
    """The .blend Blender has open (``blender -b FILE.blend --command motionrefit ...``), if any."""
    bpy = sys.modules.get("bpy")
    path = getattr(getattr(bpy, "data", None), "filepath", "") if bpy is not None else ""
    return path or None


def _input_or_open_file(value: str | None) -> str:
    if value:
        return value
    current = current_blend_file()
    if current is None:
        raise UsageError("give the INPUT file (.blend, .bvh or .npz)")
    return current


def _setting_values(args) -> dict:
    """The edit settings given on the command line, as batch keys (``None``: not given)."""
    values = {"seed": args.seed, "steps": args.steps, "guidance": args.guidance,
              "root_guidance": args.root_guidance, "coordinator": args.coordinator}
    for key in ("frames", "keep_root_path"):
        if hasattr(args, key):
            values[key] = getattr(args, key) or None
    if getattr(args, "no_clean_feet", False):
        values["clean_feet"] = False
    return values


def cmd_edit(args) -> int:
    from .core import engine

    editor = engine.get_editor(args.weights)
    settings = build_settings(editor, _setting_values(args))
    job = make_job(_input_or_open_file(args.input), args.instruction, args.output, settings, object=args.object,
                   action=args.action, in_place=args.in_place, rig_map=args.rig_map)
    result = run_job(job, editor, args.quiet)
    if not result.ok:
        print(f"error: {result.message}", file=sys.stderr)
        return 1
    print(f"{result.message} in {result.seconds:.2f} s")
    return 0


def load_jobs(path: Path) -> tuple[list, dict]:
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise CliError(f"{path}: no such job file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CliError(f"{path}: not a readable JSON job file ({exc})") from None
    except RecursionError:
        raise CliError(f"{path}: not a readable JSON job file (nested too deeply)") from None
    defaults: dict = {}
    if isinstance(data, dict):
        defaults = data.get("defaults") or {}
        data = data.get("jobs")
    if not isinstance(data, list) or not isinstance(defaults, dict):
        raise CliError(f"{path}: expected a JSON list of jobs or {{\"defaults\": {{...}}, \"jobs\": [...]}}")
    if not data:
        raise CliError(f"{path}: the job list is empty: add jobs like "
                       "{\"input\": \"clip.bvh\", \"instruction\": \"...\", \"output\": \"out.usda\"}")
    return data, defaults


def cmd_batch(args) -> int:
    from . import batch
    path = Path(args.jobs)
    entries, defaults = load_jobs(path)
    try:
        return batch.run_batch_command(entries, defaults, path.resolve().parent, JOB_KEYS, args)
    except batch.BatchError as exc:
        raise CliError(str(exc)) from None


def cmd_export_usd(args) -> int:
    args.input = _input_or_open_file(args.input)
    if _suffix(args.input) != ".blend":
        raise UsageError("export-usd reads a .blend file")
    if _suffix(args.output) not in (".usd", ".usda", ".usdc"):
        raise UsageError("export-usd writes .usd, .usda or .usdc")
    blend_io = _need_bpy("export-usd")
    from .blender.action_io import read_action
    from .io.usd import write_usd_skel
    try:
        blend_io.open_blend(args.input)
        obj = blend_io.pick_armature(args.object)
        actions = [blend_io.pick_action(obj, name) for name in (args.action or [None])]
        clips = [read_action(obj, a).with_(meta={"name": a.name}) for a in actions]
        out = write_usd_skel(clips, args.output, up_axis=args.up_axis)
    except (blend_io.BlendInputError, FileNotFoundError, ValueError) as exc:
        raise CliError(_one_line(exc)) from exc
    print(f"wrote {out} ({len(clips)} action(s): {', '.join(a.name for a in actions)})")
    return 0


def cmd_import_bvh(args) -> int:
    if _suffix(args.input) != ".bvh":
        raise UsageError("import-bvh reads a .bvh file")
    if _suffix(args.output) != ".blend":
        raise UsageError("import-bvh writes a .blend file")
    blend_io = _need_bpy("import-bvh")
    if not Path(args.input).is_file():
        raise CliError(f"{args.input}: no such file")
    from .io.bvh import BvhError
    try:
        clip = load_bvh_clip(args.input, args.rig_map)
    except BvhError as exc:
        raise CliError(_one_line(exc)) from exc
    blend_io.build_rig_file(clip, Path(args.input).stem)
    out = blend_io.save_blend_atomic(args.output)
    print(f"wrote {out} ({clip.num_frames} frames at {clip.fps:g} fps on the neutral rig)")
    return 0


def cmd_demo(args) -> int:
    from .blender.edited_action import write_edited_action
    from .core import engine
    from .demo import walk_clip
    from .io.usd import write_usd_skel

    blend_io = _need_bpy("demo (it writes .blend files)")
    out = Path(args.out)
    timings = {}
    t = time.perf_counter()
    editor = engine.get_editor(args.weights)      # first: fail before writing anything
    settings = build_settings(editor, _setting_values(args))
    timings["load networks"] = time.perf_counter() - t
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    source = walk_clip(args.seconds, 30.0)
    obj, action = blend_io.build_rig_file(source, "demo_walk")
    blend_io.save_blend_atomic(out / "demo_source.blend")
    timings["build source"] = time.perf_counter() - t
    t = time.perf_counter()
    edited = editor.edit(source, args.instruction, settings, progress=_progress_printer("demo", False))
    timings["edit"] = time.perf_counter() - t
    t = time.perf_counter()
    write_edited_action(obj, action, edited)
    blend_io.save_blend_atomic(out / "demo_edited.blend")
    write_usd_skel(edited.with_(meta={**edited.meta, "name": "demo_edited"}), out / "demo_edited.usda")
    timings["write outputs"] = time.perf_counter() - t
    print(f"demo: {source.num_frames} frames at {source.fps:g} fps, instruction {args.instruction!r}, "
          f"model {editor.model_version!r}")
    for stage, seconds in {**timings, **{f"  {k}": v for k, v in editor.stats.stages.items()}}.items():
        print(f"  {stage:<18} {seconds:8.3f} s")
    for name in ("demo_source.blend", "demo_edited.blend", "demo_edited.usda"):
        print(f"wrote {out / name}")
    return 0


COMMANDS = {"edit": cmd_edit, "batch": cmd_batch, "export-usd": cmd_export_usd, "import-bvh": cmd_import_bvh,
            "demo": cmd_demo}


def _join_negative_values(argv: list[str]) -> list[str]:
    """``--frames -50:-10`` -> ``--frames=-50:-10`` (see :data:`_NEGATIVE_VALUE_OPTIONS`)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in _NEGATIVE_VALUE_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-") \
                and (argv[i + 1][1:2].isdigit() or argv[i + 1][1:2] == "."):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def run(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``, or what follows ``--``); returns the
    exit code (0 ok, 1 failure, 2 bad arguments). Never raises ``SystemExit``."""
    if argv is None:
        argv = sys.argv[1:]
        if "--" in argv:
            argv = argv[argv.index("--") + 1:]
    argv = _join_negative_values([str(a) for a in argv])
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    if not args.command:
        parser.print_help()
        return 2
    try:
        return int(COMMANDS[args.command](args) or 0)
    except (UsageError, SettingsError) as exc:
        print(f"{parser.prog} {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (CliError, EditError, Cancelled) as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: nothing half-written was left behind (outputs are written atomically)", file=sys.stderr)
        return 130
