"""Speed benchmark: one end-to-end edit of a 10 s, 30 fps clip, per-stage timings, and the reference loop.

``python tools/bench.py`` (``make bench``). The clip is the procedural demo walk (the project's own, no
external files). Stages: load networks (once), keypoints + resampling, text embedding, sampler (network
calls counted), detail restoration, foot contacts, rotation fit. The edit's settings are one
:class:`~motionrefit_addon.core.settings.EditSettings` on the weights' defaults (``--steps`` etc. on top).

The reference row times the reference implementation's loop (torch eager, 100 DDPM steps, unbatched
classifier-free guidance; :mod:`models.eval.reference_loop`) on the same clip, text embedding, seed and
**the same weights**: the weights folder's ONNX networks evaluated in torch eager
(:mod:`models.eval.onnx_torch`, parity-checked against onnxruntime), so it runs on a fresh clone without a
training checkpoint. It needs torch (``requirements/dev.txt``); without it the row says why it was skipped.

The variations row (``--variations N``, default 4; 0 skips it) times one ``Editor.edit_variations`` run of N
candidates on the same clip and settings (one batched sampler run, N reconstructions) against the single edit
above: ``variations_s``, ``variations_ratio`` = variations_s / e2e_s (N would be N sequential edits),
``variations_sampler_s`` against ``sampler_s``.

Peak memory is the process's maximum resident set size (``resource`` on Unix, the Win32 process counters on
Windows, ``None`` where neither exists). The last line printed is one JSON object (e2e_s, fit_s, peak_mb,
speedup, ...). This is a developer tool: it is not part of the add-on package or the extension zip.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:          # `python tools/bench.py` from anywhere
    sys.path.insert(0, str(REPO))


def peak_rss_mb() -> float | None:
    """Peak resident memory of this process in MiB, or ``None`` where the platform offers no counter."""
    try:
        import resource
    except ImportError:          # Windows
        return _peak_rss_mb_windows()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss   # KiB on Linux, bytes on macOS
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def _peak_rss_mb_windows() -> float | None:
    try:
        import ctypes
        from ctypes import wintypes

        class Counters(ctypes.Structure):
            _fields_ = [("cb", wintypes.DWORD), ("PageFaultCount", wintypes.DWORD),
                        ("PeakWorkingSetSize", ctypes.c_size_t), ("WorkingSetSize", ctypes.c_size_t),
                        ("QuotaPeakPagedPoolUsage", ctypes.c_size_t), ("QuotaPagedPoolUsage", ctypes.c_size_t),
                        ("QuotaPeakNonPagedPoolUsage", ctypes.c_size_t), ("QuotaNonPagedPoolUsage", ctypes.c_size_t),
                        ("PagefileUsage", ctypes.c_size_t), ("PeakPagefileUsage", ctypes.c_size_t)]

        counters = Counters()
        counters.cb = ctypes.sizeof(Counters)
        process = ctypes.windll.kernel32.GetCurrentProcess()
        if not ctypes.windll.psapi.GetProcessMemoryInfo(process, ctypes.byref(counters), counters.cb):
            return None
        return counters.PeakWorkingSetSize / (1024.0 * 1024.0)
    except (AttributeError, OSError, ImportError):
        return None


def _round(value: float | None, digits: int = 1) -> float | None:
    return None if value is None else round(value, digits)


def run_bench(*, seconds: float = 10.0, fps: float = 30.0, instruction: str = "raise the left arm higher",
              seed: int | None = None, steps: int | None = None, guidance: float | None = None,
              root_guidance: float | None = None, coordinator_strength: float | None = None, weights=None,
              repeats: int = 1, threads: int = 2, reference: bool = True,
              reference_windows: int | None = None, variations: int = 4) -> dict:
    """Run the benchmark; returns ``{"rows": [...], "summary": {...}}`` (summary: e2e_s, fit_s, peak_mb,
    network calls, the settings, ...; ``e2e_s`` is the fastest of ``repeats`` edits, excluding the one-off
    network load which is reported as ``load_s``).

    ``reference``: also time the reference-style loop on the same weights (see the module docstring);
    ``reference_windows=N`` times only the first N windows and extrapolates per window to the whole clip
    (flagged as extrapolated; ``None``/0: every window). ``speedup`` = reference sampler seconds / add-on
    ``sampler_s`` (like for like); ``speedup_e2e`` = reference sampler seconds / add-on ``e2e_s``."""
    from motionrefit_addon.core.engine import Editor
    from motionrefit_addon.demo import walk_clip

    clip = walk_clip(seconds, fps)
    t = time.perf_counter()
    editor = Editor(weights, threads=threads)
    load_s = time.perf_counter() - t
    settings = editor.settings(seed=seed, steps=steps, guidance=guidance, root_guidance=root_guidance,
                               coordinator_strength=coordinator_strength)
    best = None
    for _ in range(max(1, int(repeats))):
        editor._text_cache.clear()      # time the text encoder too
        t = time.perf_counter()
        editor.edit(clip, instruction, settings)
        e2e = time.perf_counter() - t
        if best is None or e2e < best[0]:
            best = (e2e, editor.stats.as_dict())
    e2e, stats = best
    st = stats["stages"]
    summary = {
        "clip_frames": clip.num_frames, "clip_fps": fps, "clip_seconds": seconds,
        "model_frames": stats["model_frames"], "windows": stats["windows_sampled"],
        "steps": settings.steps, "settings": settings.as_dict(),
        "e2e_s": round(e2e, 4), "load_s": round(load_s, 4),
        "keypoints_s": round(st.get("keypoints_s", 0.0), 4), "text_s": round(st.get("text_s", 0.0), 4),
        "sampler_s": round(st.get("sampler_s", 0.0), 4), "detail_s": round(st.get("detail_s", 0.0), 4),
        "contacts_s": round(st.get("contacts_s", 0.0), 4), "fit_s": round(st.get("fit_s", 0.0), 4),
        "denoiser_calls": stats["denoiser_calls"], "coordinator_calls": stats["coordinator_calls"],
        "ms_per_network_call": round(1000.0 * st.get("sampler_s", 0.0)
                                     / max(1, stats["denoiser_calls"] + stats["coordinator_calls"]), 3),
        "peak_mb": _round(peak_rss_mb()), "model_version": editor.model_version,
        "threads": threads, "python": platform.python_version(),
    }
    rows = [("load networks (once)", load_s), ("keypoints + resample", st.get("keypoints_s", 0.0)),
            ("text embedding", st.get("text_s", 0.0)), ("sampler (ONNX)", st.get("sampler_s", 0.0)),
            ("detail restoration", st.get("detail_s", 0.0)), ("foot contacts", st.get("contacts_s", 0.0)),
            ("rotation fit", st.get("fit_s", 0.0)), ("end to end", e2e)]
    summary.update(_variations(editor, clip, instruction, settings, variations, repeats, e2e, st.get("sampler_s", 0.0)))
    if summary["variations"]:
        rows.append((f"{summary['variations']} variations (batched)", summary["variations_s"]))
    ref = _reference(clip, editor.embed(instruction), editor.manifest.folder if reference else None,
                     reference_windows, threads=threads, seed=settings.seed)
    summary.update(ref)
    if ref["reference_s"] is not None:
        summary["speedup"] = round(ref["reference_s"] / max(summary["sampler_s"], 1e-9), 2)
        summary["speedup_e2e"] = round(ref["reference_s"] / max(summary["e2e_s"], 1e-9), 2)
    else:
        summary["speedup"] = summary["speedup_e2e"] = None
    summary["peak_mb"] = _round(peak_rss_mb())   # torch's reference row counts too
    return {"rows": rows, "summary": summary}


def _variations(editor, clip, instruction: str, settings, count: int, repeats: int, single_s: float,
                single_sampler_s: float) -> dict:
    """The variations row's summary fields: the fastest of ``repeats`` runs of ``count`` candidates."""
    out = {"variations": int(count or 0), "variations_s": None, "variations_ratio": None,
           "variations_sampler_s": None, "variations_sampler_ratio": None, "variations_fit_s": None,
           "variations_denoiser_calls": None}
    if not count:
        return out
    best = None
    for _ in range(max(1, int(repeats))):
        editor._text_cache.clear()
        t = time.perf_counter()
        editor.edit_variations(clip, instruction, settings, count)
        seconds = time.perf_counter() - t
        if best is None or seconds < best[0]:
            best = (seconds, editor.stats.as_dict())
    seconds, stats = best
    sampler_s = stats["stages"].get("sampler_s", 0.0)
    out.update(variations_s=round(seconds, 4), variations_ratio=round(seconds / max(single_s, 1e-9), 2),
               variations_sampler_s=round(sampler_s, 4),
               variations_sampler_ratio=round(sampler_s / max(single_sampler_s, 1e-9), 2),
               variations_fit_s=round(stats["stages"].get("fit_s", 0.0), 4),
               variations_denoiser_calls=stats["denoiser_calls"])
    return out


def _reference(clip, text_embedding, weights_folder, windows, *, threads: int, seed: int) -> dict:
    """The reference row's summary fields; ``reference_s`` None plus ``reference_skipped`` (why) when skipped."""
    out = {"reference_s": None, "reference_windows_timed": None, "reference_extrapolated": False,
           "reference_denoiser_calls": None, "reference_coordinator_calls": None, "reference_weights": None,
           "reference_skipped": None}
    if weights_folder is None:
        out["reference_skipped"] = "reference row turned off (--no-reference)"
        return out
    missing = [m for m in ("torch", "onnx") if importlib.util.find_spec(m) is None]
    if missing:
        out["reference_skipped"] = (f"{' and '.join(missing)} not installed (the reference loop runs the weights in "
                                    f"torch eager): use the development environment, `make venv`")
        return out
    from models.eval.reference_loop import time_reference
    from motionrefit_addon.core.axes import MODEL_FPS
    from motionrefit_addon.core.fk import keypoints
    from motionrefit_addon.core.resample import resample_clip
    from motionrefit_addon.core.windows import STRIDE, WINDOW, num_windows

    kp = keypoints(resample_clip(clip, MODEL_FPS))
    total = num_windows(kp.shape[0])
    timed = total if not windows or int(windows) >= total else max(1, int(windows))
    part = kp if timed == total else kp[:WINDOW + STRIDE * (timed - 1)]
    r = time_reference(weights_folder, part, text_embedding, threads=threads, seed=seed)
    seconds = r["seconds"] * total / r["windows"]
    out.update(reference_s=round(seconds, 4), reference_windows_timed=r["windows"],
               reference_extrapolated=r["windows"] != total, reference_measured_s=round(r["seconds"], 4),
               reference_denoiser_calls=r["denoiser_calls"] * total // r["windows"],
               reference_coordinator_calls=r["coordinator_calls"] * total // r["windows"],
               reference_weights=str(weights_folder), reference_torch=r["torch"])
    return out


def format_report(report: dict) -> str:
    s = report["summary"]
    lines = [f"bench: {s['clip_seconds']:g} s clip at {s['clip_fps']:g} fps ({s['clip_frames']} frames, "
             f"{s['model_frames']} at the model rate, {s['windows']} windows, {s['steps']} steps), "
             f"model {s['model_version']!r}"]
    for name, seconds in report["rows"]:
        lines.append(f"  {name:<24} {seconds * 1000.0:10.1f} ms")
    peak = "unknown" if s["peak_mb"] is None else f"{s['peak_mb']:.0f} MiB"
    lines.append(f"  network calls: denoiser {s['denoiser_calls']}, coordinator {s['coordinator_calls']}; "
                 f"peak memory {peak}")
    if s.get("variations"):
        lines.append(f"  variations: N=1 {s['e2e_s'] * 1000.0:.1f} ms, N={s['variations']} "
                     f"{s['variations_s'] * 1000.0:.1f} ms: {s['variations_ratio']:.2f}x the time for "
                     f"{s['variations']} candidates (sampler {s['variations_sampler_ratio']:.2f}x, "
                     f"{s['variations_denoiser_calls']} batched denoiser calls)")
    if s.get("reference_s") is None:
        lines.append(f"  reference loop: skipped: {s.get('reference_skipped')}")
    else:
        how = (f"EXTRAPOLATED from {s['reference_windows_timed']} of {s['windows']} windows "
               f"({s['reference_measured_s'] * 1000.0:.1f} ms measured)" if s["reference_extrapolated"]
               else f"measured on all {s['windows']} windows")
        lines.append(f"  {'reference loop (torch)':<24} {s['reference_s'] * 1000.0:10.1f} ms   "
                     f"[eager, 100 DDPM steps, unbatched CFG, same weights; {how}]")
        lines.append(f"  speed-up: {s['speedup']:.1f}x on the sampler (reference / sampler_s), "
                     f"{s['speedup_e2e']:.1f}x against the whole add-on edit (reference / e2e_s)")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python tools/bench.py",
                                description="Times every stage of one edit of a procedural walk (default 10 s at "
                                            "30 fps) and the reference loop on the same weights; the last line "
                                            "printed is one JSON object (e2e_s, fit_s, peak_mb, speedup, ...).")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--instruction", default="raise the left arm higher")
    p.add_argument("--repeats", type=int, default=1, help="timed edits (the fastest is reported)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime and torch intra-op threads (default 2)")
    p.add_argument("--weights", default=None, metavar="DIR", help="weights folder (default: the shipped weights)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--steps", type=int, default=None, help="sampling steps (default: the weights' setting)")
    p.add_argument("--guidance", type=float, default=None)
    p.add_argument("--root-guidance", type=float, default=None, metavar="W")
    p.add_argument("--coordinator", type=float, default=None, metavar="L")
    p.add_argument("--variations", type=int, default=4, metavar="N",
                   help="also time one run of N variations (1..8, batched) against the single edit (default 4; 0 skips)")
    p.add_argument("--no-reference", action="store_true", help="skip the reference-loop row")
    p.add_argument("--reference-windows", type=int, default=2, metavar="N",
                   help="time only the first N windows of the reference loop and extrapolate per window "
                        "(default 2: the full 10 s clip takes a minute in torch eager; 0 = all windows)")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    from motionrefit_addon.core.errors import EditError, SettingsError

    try:
        report = run_bench(seconds=args.seconds, fps=args.fps, instruction=args.instruction, seed=args.seed,
                           steps=args.steps, guidance=args.guidance, root_guidance=args.root_guidance,
                           coordinator_strength=args.coordinator, weights=args.weights, repeats=args.repeats,
                           threads=args.threads, reference=not args.no_reference,
                           reference_windows=args.reference_windows, variations=args.variations)
    except EditError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, SettingsError) else 1
    print(format_report(report))
    print(json.dumps(report["summary"], sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
