"""Speed: the add-on's sampler (ONNX Runtime, batched CFG, DDIM) vs the reference-style loop (torch eager,
100 DDPM steps, two unbatched calls per step) on the same clip with the same network weights.

The add-on side is ``tools/bench.py``'s ``run_bench`` (its ``sampler_s`` stage and end-to-end time);
the reference side is :func:`models.eval.reference_loop.reference_row` on the bench's own clip (the
procedural 10 s, 30 fps demo walk) and the instruction embedding the add-on computed. Both use 2 threads.
"""
from __future__ import annotations

import json


def compare(checkpoint, *, instruction: str = "raise the left arm higher", seconds: float = 10.0,
            threads: int = 2, seed: int = 0, repeats: int = 1) -> dict:
    from tools.bench import run_bench
    from motionrefit_addon.core.engine import Editor
    from motionrefit_addon.demo import walk_clip

    from .reference_loop import reference_row

    bench = run_bench(seconds=seconds, instruction=instruction, seed=seed, repeats=repeats, reference=False)
    s = bench["summary"]
    editor = Editor()
    text = editor.text_encoder.embed([instruction])[0]
    ref = reference_row(walk_clip(seconds, 30.0), text, checkpoint, threads=threads, seed=seed, repeats=repeats)
    return {
        "clip": f"{seconds:g} s demo walk at 30 fps ({s['model_frames']} model frames, {ref['windows']} windows)",
        "instruction": instruction,
        "addon_model_version": s.get("model_version"),
        "checkpoint": ref["checkpoint"],
        "addon_sampler_s": s["sampler_s"], "addon_e2e_s": s["e2e_s"], "addon_steps": s["steps"],
        "addon_denoiser_calls": s["denoiser_calls"], "addon_coordinator_calls": s["coordinator_calls"],
        "reference_sampler_s": round(ref["seconds"], 3), "reference_denoiser_calls": ref["denoiser_calls"],
        "reference_coordinator_calls": ref["coordinator_calls"],
        "speedup_sampler": round(ref["seconds"] / max(s["sampler_s"], 1e-9), 1),
        "threads": threads, "torch": ref["torch"],
    }


def markdown(c: dict) -> str:
    return "\n".join([
        f"Clip: {c['clip']}; instruction \"{c['instruction']}\"; add-on weights `{c['addon_model_version']}`, "
        f"reference loop on `{c['checkpoint']}` (torch {c['torch']}); {c['threads']} threads each.",
        "",
        "| Loop | network calls (denoiser / coordinator) | sampler time |",
        "|---|---|---|",
        f"| Reference-style: torch eager, 100 DDPM steps, unbatched CFG | {c['reference_denoiser_calls']} / "
        f"{c['reference_coordinator_calls']} | {c['reference_sampler_s']:.2f} s |",
        f"| Add-on: ONNX Runtime, {c['addon_steps']} DDIM steps, CFG batched | {c['addon_denoiser_calls']} / "
        f"{c['addon_coordinator_calls']} | {c['addon_sampler_s']:.2f} s (end to end {c['addon_e2e_s']:.2f} s) |",
        "",
        f"Measured sampler speed-up: **{c['speedup_sampler']}x**.",
        "",
    ])


if __name__ == "__main__":  # python -m models.eval.speed CHECKPOINT
    import sys

    print(json.dumps(compare(sys.argv[1]), indent=1))
