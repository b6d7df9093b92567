"""Speed benchmark (issue 7): one end-to-end edit of a 10 s, 30 fps clip, per-stage timings.

``python -m motionrefit_addon bench``. The clip is the procedural demo walk (the project's own,
no external files). Stages: load networks (once), keypoints + resampling, text embedding,
sampler (network calls counted), detail restoration, foot contacts, rotation fit. Peak memory is
the process's maximum resident set size. The add-on path is numpy + onnxruntime only; no torch.
"""
from __future__ import annotations

import platform
import resource
import sys
import time


def peak_rss_mb() -> float:
    """Peak resident memory of this process in MiB (``ru_maxrss``: KiB on Linux, bytes on macOS)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / (1024.0 * 1024.0) if sys.platform == "darwin" else rss / 1024.0


def run_bench(*, seconds: float = 10.0, fps: float = 30.0, instruction: str = "raise the left arm higher",
              seed: int = 0, steps: int | None = None, guidance: float | None = None,
              coordinator_strength: float | None = None, weights=None, repeats: int = 1,
              threads: int = 2) -> dict:
    """Run the benchmark; returns ``{"rows": [...], "summary": {...}}`` (summary: e2e_s, fit_s,
    peak_mb, network calls, ...; ``e2e_s`` is the fastest of ``repeats`` edits, excluding the
    one-off network load which is reported as ``load_s``)."""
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
    return {"rows": rows, "summary": summary}


def format_report(report: dict) -> str:
    s = report["summary"]
    lines = [f"bench: {s['clip_seconds']:g} s clip at {s['clip_fps']:g} fps ({s['clip_frames']} frames, "
             f"{s['model_frames']} at the model rate, {s['windows']} windows, {s['steps']} steps), "
             f"model {s['model_version']!r}"]
    for name, seconds in report["rows"]:
        lines.append(f"  {name:<24} {seconds * 1000.0:10.1f} ms")
    lines.append(f"  network calls: denoiser {s['denoiser_calls']}, coordinator {s['coordinator_calls']}; "
                 f"peak memory {s['peak_mb']:.0f} MiB")
    return "\n".join(lines)
