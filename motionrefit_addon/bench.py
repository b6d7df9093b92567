"""Speed benchmark (issue 7): one end-to-end edit of a 10 s, 30 fps clip, per-stage timings.

``python -m motionrefit_addon bench``. The clip is the procedural demo walk (the project's own,
no external files). Stages: load networks (once), keypoints + resampling, text embedding,
sampler (network calls counted), detail restoration, foot contacts, rotation fit. Peak memory is
the process's maximum resident set size. The add-on path is numpy + onnxruntime only; no torch.
"""
from __future__ import annotations

import importlib.util
import platform
import resource
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: ``reference_checkpoint="auto"``: the torch checkpoint the weights were exported from (the manifest's
#: ``export.checkpoint.path``, relative to the repository), if torch and that file are there.
AUTO = "auto"


def exported_from(manifest) -> Path | None:
    """The checkpoint a weights folder was exported from, as its manifest records it (``None``: not recorded)."""
    rel = (manifest.export.get("checkpoint") or {}).get("path")
    if not rel:
        return None
    p = Path(rel)
    return p if p.is_absolute() else REPO / p


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def run_bench(*, seconds: float = 10.0, fps: float = 30.0, instruction: str = "raise the left arm higher",
              seed: int = 0, steps: int | None = None, guidance: float | None = None,
              coordinator_strength: float | None = None, weights=None, repeats: int = 1,
              threads: int = 2, reference_checkpoint=AUTO, reference_windows: int | None = None) -> dict:
    """Run the benchmark; returns ``{"rows": [...], "summary": {...}}`` (summary: e2e_s, fit_s,
    peak_mb, network calls, ...; ``e2e_s`` is the fastest of ``repeats`` edits, excluding the
    one-off network load which is reported as ``load_s``).

    ``reference_checkpoint``: also time the reference-style loop (torch eager, 100 DDPM steps,
    unbatched classifier-free guidance; :mod:`models.eval.reference_loop`) on the same clip, text
    embedding and seed: ``"auto"`` (default) uses the checkpoint the weights were exported from
    (:func:`exported_from`) when torch and that file exist, a path uses that file, ``None`` skips the row. ``reference_windows=N`` times only
    the first N windows and extrapolates per window to the whole clip (flagged as extrapolated).
    ``speedup`` = reference sampler seconds / add-on ``sampler_s`` (like for like);
    ``speedup_e2e`` = reference sampler seconds / add-on ``e2e_s`` (the whole add-on edit)."""
    from .core.engine import Editor
    from .demo import walk_clip

    clip = walk_clip(seconds, fps)
    t = time.perf_counter()
    editor = Editor(weights, threads=threads)
    load_s = time.perf_counter() - t
    best = None
    for _ in range(max(1, int(repeats))):
        editor._text_cache.clear()      # time the text encoder too
        t = time.perf_counter()
        editor.edit(clip, instruction, seed=seed, steps=steps, guidance=guidance,
                    coordinator_strength=coordinator_strength)
        e2e = time.perf_counter() - t
        if best is None or e2e < best[0]:
            best = (e2e, editor.stats.as_dict())
    e2e, stats = best
    st = stats["stages"]
    summary = {
        "clip_frames": clip.num_frames, "clip_fps": fps, "clip_seconds": seconds,
        "model_frames": stats["model_frames"], "windows": stats["windows_sampled"],
        "steps": editor.defaults["steps"] if steps is None else int(steps),
        "e2e_s": round(e2e, 4), "load_s": round(load_s, 4),
        "keypoints_s": round(st.get("keypoints_s", 0.0), 4), "text_s": round(st.get("text_s", 0.0), 4),
        "sampler_s": round(st.get("sampler_s", 0.0), 4), "detail_s": round(st.get("detail_s", 0.0), 4),
        "contacts_s": round(st.get("contacts_s", 0.0), 4), "fit_s": round(st.get("fit_s", 0.0), 4),
        "denoiser_calls": stats["denoiser_calls"], "coordinator_calls": stats["coordinator_calls"],
        "ms_per_network_call": round(1000.0 * st.get("sampler_s", 0.0)
                                     / max(1, stats["denoiser_calls"] + stats["coordinator_calls"]), 3),
        "peak_mb": round(peak_rss_mb(), 1), "model_version": editor.model_version,
        "threads": threads, "python": platform.python_version(),
    }
    rows = [("load networks (once)", load_s), ("keypoints + resample", st.get("keypoints_s", 0.0)),
            ("text embedding", st.get("text_s", 0.0)), ("sampler (ONNX)", st.get("sampler_s", 0.0)),
            ("detail restoration", st.get("detail_s", 0.0)), ("foot contacts", st.get("contacts_s", 0.0)),
            ("rotation fit", st.get("fit_s", 0.0)), ("end to end", e2e)]
    if reference_checkpoint == AUTO:
        reference_checkpoint = exported_from(editor.manifest) or Path("(not recorded in the manifest)")
    ref = _reference(clip, editor.embed(instruction), reference_checkpoint, reference_windows,
                     threads=threads, seed=seed)
    summary.update(ref)
    if ref["reference_s"] is not None:
        summary["speedup"] = round(ref["reference_s"] / max(summary["sampler_s"], 1e-9), 2)
        summary["speedup_e2e"] = round(ref["reference_s"] / max(summary["e2e_s"], 1e-9), 2)
    else:
        summary["speedup"] = summary["speedup_e2e"] = None
    summary["peak_mb"] = round(peak_rss_mb(), 1)   # torch's reference row counts too
    return {"rows": rows, "summary": summary}


def _reference(clip, text_embedding, checkpoint, windows, *, threads: int, seed: int) -> dict:
    """The reference row's summary fields; ``reference_s`` None plus ``reference_skipped`` (why) when skipped."""
    out = {"reference_s": None, "reference_windows_timed": None, "reference_extrapolated": False,
           "reference_denoiser_calls": None, "reference_coordinator_calls": None, "reference_checkpoint": None, "reference_skipped": None}
    if checkpoint is None or str(checkpoint).lower() in ("none", "off", ""):
        out["reference_skipped"] = "reference row turned off (--no-reference)"
        return out
    path = Path(checkpoint)
    if importlib.util.find_spec("torch") is None:
        out["reference_skipped"] = "torch is not installed (the reference loop runs in torch eager)"
        return out
    if not path.is_file():
        out["reference_skipped"] = f"no reference checkpoint at {path} (pass --reference-checkpoint PATH)"
        return out
    try:   # torch is imported only in here, never by the add-on itself
        from models.eval.reference_loop import time_reference
    except ImportError as exc:
        out["reference_skipped"] = f"cannot import models.eval.reference_loop ({exc}); run from the repository root"
        return out
    from .core.axes import MODEL_FPS
    from .core.fk import keypoints
    from .core.resample import resample_clip
    from .core.windows import STRIDE, WINDOW, num_windows

    kp = keypoints(resample_clip(clip, MODEL_FPS))
    total = num_windows(kp.shape[0])
    timed = total if not windows or int(windows) >= total else max(1, int(windows))
    part = kp if timed == total else kp[:WINDOW + STRIDE * (timed - 1)]
    r = time_reference(path, part, text_embedding, threads=threads, seed=seed)
    seconds = r["seconds"] * total / r["windows"]
    out.update(reference_s=round(seconds, 4), reference_windows_timed=r["windows"],
               reference_extrapolated=r["windows"] != total, reference_measured_s=round(r["seconds"], 4),
               reference_denoiser_calls=r["denoiser_calls"] * total // r["windows"],
               reference_coordinator_calls=r["coordinator_calls"] * total // r["windows"],
               reference_checkpoint=str(path), reference_torch=r["torch"])
    return out


def format_report(report: dict) -> str:
    s = report["summary"]
    lines = [f"bench: {s['clip_seconds']:g} s clip at {s['clip_fps']:g} fps ({s['clip_frames']} frames, "
             f"{s['model_frames']} at the model rate, {s['windows']} windows, {s['steps']} steps), "
             f"model {s['model_version']!r}"]
    for name, seconds in report["rows"]:
        lines.append(f"  {name:<24} {seconds * 1000.0:10.1f} ms")
    lines.append(f"  network calls: denoiser {s['denoiser_calls']}, coordinator {s['coordinator_calls']}; "
                 f"peak memory {s['peak_mb']:.0f} MiB")
    if s.get("reference_s") is None:
        lines.append(f"  reference loop: skipped: {s.get('reference_skipped')}")
    else:
        how = (f"EXTRAPOLATED from {s['reference_windows_timed']} of {s['windows']} windows "
               f"({s['reference_measured_s'] * 1000.0:.1f} ms measured)" if s["reference_extrapolated"]
               else f"measured on all {s['windows']} windows")
        lines.append(f"  {'reference loop (torch)':<24} {s['reference_s'] * 1000.0:10.1f} ms   "
                     f"[eager, 100 DDPM steps, unbatched CFG; {how}]")
        lines.append(f"  speed-up: {s['speedup']:.1f}x on the sampler (reference / sampler_s), "
                     f"{s['speedup_e2e']:.1f}x against the whole add-on edit (reference / e2e_s)")
    return "\n".join(lines)
