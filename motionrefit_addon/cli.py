"""The MotionReFit command line: one entry point, :func:`run`, behind three doors.

* ``python -m motionrefit_addon SUBCOMMAND ...`` (with the PyPI ``bpy`` module for .blend files);
* ``blender -b --command motionrefit SUBCOMMAND ...`` (the extension registers :func:`run` with
  ``bpy.utils.register_cli_command``; see ``blender/cli_command.py``);
* Python: ``from motionrefit_addon.cli import run; run(["edit", ...])``.

Subcommands (``--help`` on each)::

    edit INPUT --instruction TEXT -o OUTPUT [--frames A:B] [--seed N] [--steps N] [--guidance W]
         [--coordinator L] [--object NAME] [--action NAME] [--in-place] [--no-clean-feet] [--keep-root-path] [--weights DIR]
         [--rig-map FILE|auto|FAMILY]
    batch JOBS.json [--workers N | --cluster ADDRESS] [--skip-existing] [--part K/N] [--weights DIR]
    export-usd INPUT.blend -o OUT.usda [--object NAME] [--action NAME]
    import-bvh IN.bvh -o OUT.blend [--rig-map FILE|auto|FAMILY]
    demo --out DIR [--seconds S] [--instruction TEXT] [--steps N] [--weights DIR]
    bench [--seconds 10] [--fps 30] [--steps N] [--weights DIR] [--reference-checkpoint PATH]
          [--reference-windows N] [--no-reference]

Inputs: ``.blend`` (the named or only SMPL-X armature and its assigned or named action), ``.bvh``
(a BVH on the SMPL-X tree, e.g. written by this tool, reads back directly; any other humanoid
skeleton -- Bandai Namco, CMU, Mixamo, Unreal names, ... -- is retargeted through the rig maps,
``--rig-map``) or ``.npz`` (AMASS-style SMPL-X); frames of .bvh and
.npz inputs are numbered from 1, as Blender's importers place them. Outputs by
extension: ``.blend`` (the edited action added next to the source; an input .blend is never
overwritten unless ``--in-place``), ``.usd/.usda/.usdc``, ``.bvh``, ``.npz``. Every output is
written to a temporary file and moved into place. Exit codes: 0 success, 1 the edit or a file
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

INPUT_SUFFIXES = (".blend", ".bvh", ".npz")
OUTPUT_SUFFIXES = (".blend", ".usd", ".usda", ".usdc", ".bvh", ".npz")
#: Frame number of the first frame of a .bvh/.npz input (as Blender's importers place it).
FIRST_FILE_FRAME = 1
JOB_KEYS = {"input", "instruction", "output", "frames", "seed", "steps", "guidance", "coordinator",
            "object", "action", "in_place", "clean_feet", "keep_root_path"}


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


def parse_frames(text: str | Sequence[int] | None) -> tuple[int, int] | None:
    """``"A:B"`` (or ``[A, B]``) -> ``(A, B)``, inclusive frame numbers; ``None`` passes through."""
    if text is None:
        return None
    if isinstance(text, (list, tuple)):
        if len(text) != 2:
            raise UsageError(f"frames must be [first, last], got {text!r}")
        a, b = text
    else:
        parts = str(text).replace("..", ":").split(":")
        if len(parts) != 2:
            raise UsageError(f"--frames must look like FIRST:LAST (e.g. 20:80), got {text!r}")
        a, b = parts
    try:
        a, b = int(a), int(b)
    except (TypeError, ValueError):
        raise UsageError(f"--frames needs whole frame numbers FIRST:LAST, got {text!r}") from None
    if a > b:
        raise UsageError(f"--frames {a}:{b} is reversed: FIRST must not be after LAST")
    return a, b


def _add_sampler_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="random seed (the result is deterministic for a seed)")
    p.add_argument("--steps", type=int, default=None, help="denoising steps (default: the weights' setting)")
    p.add_argument("--guidance", type=float, default=None, help="classifier-free guidance weight")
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
                                   "and optional frames, seed, steps, guidance, coordinator, object, action, in_place, "
                                   "clean_feet, keep_root_path; or {\"defaults\": {...}, \"jobs\": [...]}). Relative paths are relative to the "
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

    p = sub.add_parser("bench", help="speed benchmark: end to end on a 10 s, 30 fps clip",
                       description="Times every stage of one edit of a procedural 10 s, 30 fps walk; the last "
                                   "line printed is one JSON object (e2e_s, fit_s, peak_mb, ...).")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--instruction", default="raise the left arm higher")
    p.add_argument("--repeats", type=int, default=1, help="timed edits (the fastest is reported)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads (default 2)")
    p.add_argument("--reference-checkpoint", default="auto", metavar="PATH",
                   help="torch last.pt for the reference-loop row (torch eager, 100 DDPM steps, unbatched CFG); "
                        "default: the checkpoint the weights were exported from (their manifest's export.checkpoint.path) "
                        "if it and torch exist, else the row is skipped")
    p.add_argument("--no-reference", action="store_true", help="skip the reference-loop row")
    p.add_argument("--reference-windows", type=int, default=2, metavar="N",
                   help="time only the first N windows of the reference loop and extrapolate per window "
                        "(default 2: the full 10 s clip takes minutes in torch eager; 0 = all windows)")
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


def _atomic_path(path: Path) -> Path:
    from .core.atomic import temp_path
    return temp_path(path)


def write_output(loaded: Loaded, edited, output: str | Path, instruction: str) -> Path:
    """Write ``edited`` to ``output`` by its extension (atomically)."""
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    kind = _suffix(output)
    name = f"{loaded.name} | {' '.join(instruction.split())}"
    if kind in (".usd", ".usda", ".usdc"):
        from .core.usd import write_usd_skel
        return write_usd_skel(edited.with_(meta={**edited.meta, "name": name}), output)
    if kind == ".npz":
        from .io.npz import write_npz
        return write_npz(edited, output)
    if kind == ".bvh":
        from .io.bvh import write_bvh
        tmp = _atomic_path(output)
        try:
            write_bvh(edited, tmp)
            os.replace(tmp, output)
        finally:
            if tmp.exists():
                tmp.unlink()
        return output
    if kind == ".blend":
        import bpy  # noqa: F401  (needed below)
        blend_io = _need_bpy("writing .blend files")
        if loaded.kind == "blend":
            obj = bpy.data.objects[loaded.obj_name]
            source = bpy.data.actions.get(loaded.action_name)
        else:
            obj, source = blend_io.build_rig_file(loaded.clip, loaded.name)
        blend_io.add_edited_action(obj, source, edited, instruction)
        return blend_io.save_blend_atomic(output)
    raise UsageError(f"output {output.name!r}: unsupported type; use one of {', '.join(OUTPUT_SUFFIXES)}")


# ----------------------------------------------------------------------------------------------
# Edit jobs (shared by `edit` and `batch`)
# ----------------------------------------------------------------------------------------------
@dataclass
class Job:
    input: Path
    instruction: str
    output: Path
    frames: tuple[int, int] | None = None
    seed: int = 0
    steps: int | None = None
    guidance: float | None = None
    coordinator: float | None = None
    object: str | None = None
    action: str | None = None
    in_place: bool = False
    clean_feet: bool = True
    keep_root_path: bool = False
    rig_map: str = "auto"         # bone map for a non-SMPL-X .bvh input (see load_bvh_clip)


@dataclass
class JobResult:
    job: Job | None
    ok: bool
    seconds: float
    message: str
    stats: dict = field(default_factory=dict)


def make_job(input: str | Path, instruction: str, output: str | Path | None, *, frames=None, seed=0, steps=None,
             guidance=None, coordinator=None, object=None, action=None, in_place=False, clean_feet=True,
             keep_root_path=False, base: Path | None = None, rig_map: str | None = "auto") -> Job:
    """Validate one job's arguments (raises :class:`UsageError`)."""
    def resolve(p):
        p = Path(os.path.expanduser(str(p)))
        return p if p.is_absolute() or base is None else base / p

    if not isinstance(instruction, str) or not instruction.strip():
        raise UsageError("the instruction is empty: give --instruction 'what should change'")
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
    if steps is not None and int(steps) < 1:
        raise UsageError(f"--steps must be at least 1, got {steps}")
    if _suffix(src) != ".blend" and (object or action):
        raise UsageError("--object/--action only apply to .blend inputs")
    return Job(src, instruction, dst, parse_frames(frames), int(seed), None if steps is None else int(steps),
               None if guidance is None else float(guidance), None if coordinator is None else float(coordinator),
               object, action, bool(in_place), bool(clean_feet), bool(keep_root_path), rig_map or "auto")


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


def run_job(job: Job, weights=None, quiet: bool = False) -> JobResult:
    """Run one edit job; never raises for expected failures (returns ``ok=False`` with the message)."""
    from .core import engine

    t0 = time.perf_counter()
    try:
        loaded = load_input(job.input, job.object, job.action, job.rig_map)
        editor = engine.get_editor(weights)
        edited = editor.edit(loaded.clip, job.instruction, job.frames, seed=job.seed, steps=job.steps,
                             guidance=job.guidance, coordinator_strength=job.coordinator,
                             progress=_progress_printer(job.input.name, quiet), clean_feet=job.clean_feet,
                             keep_root_path=job.keep_root_path)
        replaced = job.output.exists() and not job.in_place
        out = write_output(loaded, edited, job.output, job.instruction)
        stats = editor.stats.as_dict()
        return JobResult(job, True, time.perf_counter() - t0,
                         f"wrote {out} ({edited.num_frames} frames at {edited.fps:g} fps"
                         f"{'; replaced the file that was there' if replaced else ''})", stats)
    except (engine.EditError, engine.Cancelled, CliError, UsageError, FileNotFoundError, ValueError, OSError) as exc:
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


def cmd_edit(args) -> int:
    job = make_job(_input_or_open_file(args.input), args.instruction, args.output, frames=args.frames, seed=args.seed,
                   steps=args.steps, guidance=args.guidance, coordinator=args.coordinator, object=args.object,
                   action=args.action, in_place=args.in_place, clean_feet=not args.no_clean_feet,
                   keep_root_path=args.keep_root_path, rig_map=args.rig_map)
    result = run_job(job, args.weights, args.quiet)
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
    from .core.usd import write_usd_skel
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
    from .core import engine
    from .core.usd import write_usd_skel
    from .demo import walk_clip

    blend_io = _need_bpy("demo (it writes .blend files)")
    out = Path(args.out)
    timings = {}
    t = time.perf_counter()
    editor = engine.get_editor(args.weights)      # first: fail before writing anything
    timings["load networks"] = time.perf_counter() - t
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    source = walk_clip(args.seconds, 30.0)
    obj, action = blend_io.build_rig_file(source, "demo_walk")
    blend_io.save_blend_atomic(out / "demo_source.blend")
    timings["build source"] = time.perf_counter() - t
    t = time.perf_counter()
    edited = editor.edit(source, args.instruction, seed=args.seed, steps=args.steps, guidance=args.guidance,
                         coordinator_strength=args.coordinator,
                         progress=_progress_printer("demo", False))
    timings["edit"] = time.perf_counter() - t
    t = time.perf_counter()
    blend_io.add_edited_action(obj, action, edited, args.instruction)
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


def cmd_bench(args) -> int:
    from .bench import format_report, run_bench
    report = run_bench(seconds=args.seconds, fps=args.fps, instruction=args.instruction, seed=args.seed,
                       steps=args.steps, guidance=args.guidance, coordinator_strength=args.coordinator,
                       weights=args.weights, repeats=args.repeats, threads=args.threads,
                       reference_checkpoint=None if args.no_reference else args.reference_checkpoint,
                       reference_windows=args.reference_windows)
    print(format_report(report))
    print(json.dumps(report["summary"], sort_keys=True))
    return 0


COMMANDS = {"edit": cmd_edit, "batch": cmd_batch, "export-usd": cmd_export_usd, "import-bvh": cmd_import_bvh,
            "demo": cmd_demo, "bench": cmd_bench}


def run(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``, or what follows ``--``); returns the
    exit code (0 ok, 1 failure, 2 bad arguments). Never raises ``SystemExit``."""
    if argv is None:
        argv = sys.argv[1:]
        if "--" in argv:
            argv = argv[argv.index("--") + 1:]
    argv = [str(a) for a in argv]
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
    from .core.engine import Cancelled, EditError
    try:
        return int(COMMANDS[args.command](args) or 0)
    except UsageError as exc:
        print(f"{parser.prog} {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (CliError, EditError, Cancelled) as exc:
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: nothing half-written was left behind (outputs are written atomically)", file=sys.stderr)
        return 130
