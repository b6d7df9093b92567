"""The sampler-side ablation sweeps and plots of ``python -m models.eval --ablations`` (``docs/results.md`` itself
is :mod:`models.eval.results_doc`)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .harness import generate, row_settings, score
from .pipeline import TASK_TITLES

STRENGTHS = (0.0, 1.0, 4.0, 16.0, 64.0)
STEPS = (10, 25, 50)


def run_ablations(evaluator, test, nets, fig_dir: Path, runs: int = 2) -> dict:
    """Sampler-side ablations on one task (no retraining needed): coordinator strength and sampling steps.
    Writes ``fig_dir/ablation_coordinator_strength.png`` and ``fig_dir/ablation_steps.png``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    emb: dict = {}
    out = {"task": test.task, "runs": runs, "coordinator_strength": {}, "steps": {}}

    def mean_scores(**kw):
        per = []
        for r in range(runs):
            edited, _ = generate(nets, test, run=r, settings=row_settings(nets, **kw))
            per.append(score(evaluator, test, edited, np.random.default_rng(r), emb))
        return {k: float(np.mean([p[k] for p in per])) for k in per[0]}

    if nets.coordinator_grad_fn is not None:
        for s in STRENGTHS:
            out["coordinator_strength"][s] = mean_scores(coordinator_strength=s)
    for n in STEPS:
        t0 = time.time()
        out["steps"][n] = mean_scores(steps=n, coordinator_strength=0.0)
        out["steps"][n]["seconds"] = (time.time() - t0) / runs
    fig_dir.mkdir(parents=True, exist_ok=True)
    for key, xlabel, name in (("coordinator_strength", "coordinator strength", "ablation_coordinator_strength.png"),
                              ("steps", "DDIM sampling steps", "ablation_steps.png")):
        pts = out[key]
        if not pts:
            continue
        xs = sorted(pts)
        fig, ax = plt.subplots(1, 4, figsize=(15, 3.4))
        ax[0].plot(xs, [pts[x]["E2T AvgR"] for x in xs], "o-", label="E2T AvgR (lower = closer to target)")
        ax[0].plot(xs, [pts[x]["E2S AvgR"] for x in xs], "s-", label="E2S AvgR")
        ax[0].legend(fontsize=7)
        ax[1].plot(xs, [pts[x]["E2T R@1"] for x in xs], "o-")
        ax[1].set_ylabel("E2T R@1 (%)")
        ax[2].plot(xs, [pts[x]["FID"] for x in xs], "o-")
        ax[2].set_ylabel("FID (evaluator latents)")
        ax[3].plot(xs, [pts[x]["FS"] for x in xs], "o-")
        ax[3].set_ylabel("foot score")
        for a in ax:
            a.set_xlabel(xlabel)
            if key == "coordinator_strength":
                a.set_xscale("symlog", linthresh=1.0)
        fig.suptitle(f"{TASK_TITLES.get(test.task, test.task)}: {len(test)} test cases, mean of {runs} runs")
        fig.tight_layout()
        fig.savefig(fig_dir / name, dpi=80)
        plt.close(fig)
    return out
