"""The MotionReFit command line: one entry point, :func:`run`, behind three doors.

* ``python -m motionrefit_addon SUBCOMMAND ...`` (with the PyPI ``bpy`` module for .blend files);
* ``blender -b --command motionrefit SUBCOMMAND ...`` (the extension registers :func:`run` with
  ``bpy.utils.register_cli_command``; see ``blender/cli_command.py``);
* Python: ``from motionrefit_addon.cli import run; run(["edit", ...])``.

Subcommands (``--help`` on each)::

    edit INPUT --instruction TEXT -o OUTPUT [--frames A:B] [--seed N] [--steps N] [--guidance W]
         [--root-guidance W] [--coordinator L] [--object NAME] [--action NAME] [--in-place] [--no-clean-feet]
         [--keep-root-path] [--affect PART] [--key-tolerance DEG] [--key-tolerance-cm CM] [--variations N] [--weights DIR]
         [--rig-map FILE|auto|FAMILY]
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
(``.usd/.usda/.usdc``, ``.bvh``, ``.npz``). ``--variations N`` (1..8) samples N candidates in one batched run,
seeds ``--seed`` .. ``--seed + N - 1`` (each equals the single edit with its seed): a ``.blend`` output gets one
action per variation (``"<source> | <instruction> (vK)"``, listed by the panel's Variations box), any other
output one file per variation, ``OUT_v1.usda`` .. ``OUT_vN.usda``. Every output is written to a temporary file and moved into place. Exit codes: 0 success, 1 the edit or a file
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

from .core.errors import Cancelled, EditError, SettingsError
from .jobs import (FIRST_FILE_FRAME, INPUT_SUFFIXES, JOB_KEYS, OUTPUT_SUFFIXES, SETTING_OPTIONS,  # noqa: F401
                   CliError, Job, JobResult, Loaded, UsageError, _need_bpy, _one_line, _progress_printer, _suffix,
                   build_settings, load_bvh_clip, load_input, make_job, parse_frames, run_job, write_output)

#: Options whose value may start with "-" (``--frames -50:-10``, ``--coordinator -1e9``): argparse would
#: take such a value for an option; the command line joins them (``--frames=-50:-10``) before parsing.
_NEGATIVE_VALUE_OPTIONS = ("--frames", "--seed", "--steps", "--guidance", "--root-guidance", "--coordinator",
                           "--variations")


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
    from .core.affect import CHOICES as _AFFECT
    p.add_argument("--affect", default=None, choices=list(_AFFECT), metavar="PART",
                   help="the body parts the edit may change; the others follow the source exactly: "
                        + ", ".join(_AFFECT) + " (default auto: decided from the instruction; whole_body locks nothing)")
    p.add_argument("--key-tolerance", type=float, default=None, metavar="DEG",
                   help="for .blend outputs: how far (degrees) a bone's keys may stray from the edit at any frame "
                        "(default 0.5; 0 keys every frame); bones the edit moves less keep their own keys")
    p.add_argument("--key-tolerance-cm", type=float, default=None, metavar="CM",
                   help="the same for the pelvis location, in cm (default 0.5)")
    p.add_argument("--rig-map", default="auto", metavar="FILE|auto|FAMILY",
                   help="bone map for a .bvh input that is not on the SMPL-X tree or a .blend armature that is not "
                        "SMPL-X: auto (detect by bone names, plus the mapping stored in the Rig Mapping panel; "
                        "default), a family (mixamo, rigify, unreal, cmu, bandai, ...) or a JSON map file (a preset "
                        "saved from the Rig Mapping panel)")
    p.add_argument("--variations", type=int, default=1, metavar="N",
                   help="sample N candidates (1..8) in one batched run, seeds SEED..SEED+N-1: a .blend output holds "
                        "one action per variation, other outputs become OUT_v1.EXT .. OUT_vN.EXT (default 1)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output")
    _add_sampler_options(p)

    p = sub.add_parser("batch", help="run a JSON list of edit jobs",
                       description="Run every job of JOBS.json (a list of objects with input, instruction, output "
                                   "and optional frames, seed, steps, guidance, root_guidance, coordinator, object, action, "
                                   "in_place, clean_feet, keep_root_path, affect, key_tolerance, key_tolerance_cm, variations; or {\"defaults\": {...}, \"jobs\": [...]}). Relative paths are relative to the "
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
    for key in ("frames", "keep_root_path", "affect"):
        if hasattr(args, key):
            values[key] = getattr(args, key) or None
    for key in ("key_tolerance", "key_tolerance_cm"):
        if getattr(args, key, None) is not None:
            values[key] = getattr(args, key)
    if getattr(args, "no_clean_feet", False):
        values["clean_feet"] = False
    return values


def cmd_edit(args) -> int:
    from .core import engine

    editor = engine.get_editor(args.weights)
    settings = build_settings(editor, _setting_values(args))
    job = make_job(_input_or_open_file(args.input), args.instruction, args.output, settings, object=args.object,
                   action=args.action, in_place=args.in_place, rig_map=args.rig_map, variations=args.variations)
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
