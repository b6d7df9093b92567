"""Three example edits with the shipped weights, drawn as stick figures
(``python -m models.examples --out docs/figures``).

Each figure is a filmstrip of 6 evenly spaced frames, front view (top row, x = body's left) and
side view (bottom row, z = forward), original in blue and edited in red, each centred on its own pelvis, metres, Y-up. The caption
is the mean keypoint displacement (edited vs original, both relative to the pelvis) per body part
in cm, which is also printed. The weights are whatever ``motionrefit_addon/weights/`` ships; the
figures show what that model actually does, under-trained or not.
"""
from __future__ import annotations

import argparse
import glob
import textwrap
from pathlib import Path

import numpy as np

from motionrefit_addon.core import engine
from motionrefit_addon.core.fk import keypoints
from motionrefit_addon.core.skeleton import BODY_PARTS, KEYPOINT_PARENTS
from motionrefit_addon.demo.walk import walk_clip

N_FRAMES = 6
BANDAI_GLOB = "cache/bandai/dataset-2/data/dataset-2_walk_normal_*.bvh"


def part_displacement_cm(kp_a: np.ndarray, kp_b: np.ndarray) -> dict[str, float]:
    """Mean per-part keypoint displacement (cm), positions relative to the pelvis (keypoint 0);
    ``root_xz``: mean horizontal pelvis offset (cm), the root drift."""
    n = min(len(kp_a), len(kp_b))
    ra = kp_a[:n] - kp_a[:n, :1]
    rb = kp_b[:n] - kp_b[:n, :1]
    d = np.linalg.norm(ra - rb, axis=-1) * 100.0          # (F, K)
    out = {p: float(d[:, list(j)].mean()) for p, j in BODY_PARTS.items() if p in ("left_arm", "right_arm", "torso")}
    out["legs"] = float(d[:, list(BODY_PARTS["left_leg"]) + list(BODY_PARTS["right_leg"])].mean())
    out["root_xz"] = float(np.linalg.norm((kp_a[:n, 0] - kp_b[:n, 0])[:, [0, 2]], axis=-1).mean() * 100.0)
    return out


def _bones(ax, p: np.ndarray, h: int, color: str, x0: float) -> None:
    for j, parent in enumerate(KEYPOINT_PARENTS):
        if parent >= 0:
            ax.plot([p[j, h] - x0, p[parent, h] - x0], [p[j, 1], p[parent, 1]], color=color, lw=1.6)


def draw_example(out: Path, title: str, kp_o: np.ndarray, kp_e: np.ndarray, caption: str) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(len(kp_o), len(kp_e))
    frames = np.linspace(0, n - 1, N_FRAMES).round().astype(int)
    fig, axes = plt.subplots(2, N_FRAMES, figsize=(2.2 * N_FRAMES, 7.0), sharey=True)
    ymax = max(kp_o[:n, :, 1].max(), kp_e[:n, :, 1].max()) + 0.1
    for c, f in enumerate(frames):
        for r, (h, name) in enumerate(((0, "front (x: body left)"), (2, "side (z: forward)"))):
            ax = axes[r, c]
            # each figure centred on its own pelvis (the root drift is in the caption)
            _bones(ax, kp_o[f], h, "tab:blue", kp_o[f, 0, h])
            _bones(ax, kp_e[f], h, "tab:red", kp_e[f, 0, h])
            ax.set_xlim(-0.9, 0.9)
            ax.set_ylim(-0.05, ymax)
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
            if r == 0:
                ax.set_title(f"frame {f}", fontsize=9)
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
    fig.suptitle(f'"{title}"   (original blue, edited red, metres)', fontsize=13)
    fig.text(0.5, 0.015, "\n".join(textwrap.wrap(caption, 150)), ha="center", fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def _clips():
    walk = walk_clip(4.0, 30.0, seed=0)
    files = sorted(glob.glob(BANDAI_GLOB))
    if files:
        from motionrefit_addon.io.bandai import load_bandai_clip
        old_src, old_clip = Path(files[0]).name, load_bandai_clip(files[0])
    else:
        print(f"note: no Bandai clip at {BANDAI_GLOB}; example 2 uses the procedural demo walk instead")
        old_src, old_clip = "demo walk", walk
    return [
        ("raise the left arm higher", "demo walk", walk),
        ("walk like an old man", old_src, old_clip),
        ("wave with the right hand", "demo walk", walk),
    ]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    editor = engine.get_editor(threads=1)
    print(f"weights: {editor.model_version}")
    print(f"{'example':<8} {'instruction':<28} {'clip':<36} {'L arm':>6} {'R arm':>6} {'legs':>6} {'torso':>6} {'root':>6}  (cm)")
    for i, (instr, src, clip) in enumerate(_clips(), 1):
        edited = editor.edit(clip, instr, editor.settings(seed=args.seed))
        kp_o, kp_e = keypoints(clip), keypoints(edited)
        d = part_displacement_cm(kp_o, kp_e)
        print(f"{i:<8} {instr:<28} {src:<36} {d['left_arm']:6.1f} {d['right_arm']:6.1f} {d['legs']:6.1f} {d['torso']:6.1f} {d['root_xz']:6.1f}")
        caption = (f"clip: {src}, {len(kp_o)} frames, seed {args.seed}.  Mean keypoint displacement vs original, "
                   f"relative to the pelvis: left arm {d['left_arm']:.1f} cm, right arm {d['right_arm']:.1f} cm, "
                   f"legs {d['legs']:.1f} cm, torso {d['torso']:.1f} cm; mean horizontal pelvis drift {d['root_xz']:.1f} cm "
                   f"(each figure is drawn centred on its own pelvis).")
        print("  ->", draw_example(args.out / f"example_{i}.png", instr, kp_o, kp_e, caption))


if __name__ == "__main__":
    main()
