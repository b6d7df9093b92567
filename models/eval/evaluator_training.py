"""Training data, training loop and validation scores of the retrieval evaluator (:mod:`models.evaluator`).

Data: random 16-frame windows at the model rate (10 fps) from the **training-split** clips of the
prepared corpus, each canonicalised by its own first frame, paired with a templated caption of the
clip's labels (:func:`caption`), embedded once with the shipped MiniLM :class:`TextEncoder`.
Deterministic for a seed: windows come from one ``numpy`` generator, torch is seeded, training runs
on a fixed number of threads.

Validation (on the validation-split clips, never seen in training), galleries of 32 windows:

* ``m2t``: motion-to-caption retrieval; a caption counts as correct when it is the query's own
  caption text (equal captions are the same item, TMR's thresholded-GT rule);
* ``m2m``: window-to-window retrieval: two non-overlapping windows of the same clip should be each
  other's nearest neighbour (does the embedding identify a motion, not just its label?).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from motionrefit_addon.core.canonical import canonicalize
from motionrefit_addon.core.windows import WINDOW

from . import metrics as M

#: Verb phrases of the Bandai contents ("a person ..."), both datasets.
CONTENT_PHRASES = {
    "walk": "walks forward",
    "run": "runs forward",
    "dash": "sprints forward",
    "walk-back": "walks backwards",
    "walk-left": "walks sideways to the left",
    "walk-right": "walks sideways to the right",
    "walk-turn-left": "walks and turns left",
    "walk-turn-right": "walks and turns right",
    "bow": "bows",
    "bye": "waves goodbye with one hand",
    "byebye": "waves goodbye with both hands",
    "guide": "points the way with an arm",
    "respond": "responds with a gesture",
    "call": "calls someone over with a hand",
    "punch": "punches",
    "kick": "kicks",
    "slash": "slashes with a sword",
    "dance-long": "dances",
    "dance-short": "dances",
    "wave-both-hands": "waves both hands",
    "wave-left-hand": "waves the left hand",
    "wave-right-hand": "waves the right hand",
    "raise-up-both-hands": "raises both hands",
    "raise-up-left-hand": "raises the left hand",
    "raise-up-right-hand": "raises the right hand",
}
#: Adverbial phrases of the Bandai styles.
STYLE_PHRASES = {
    "normal": "normally",
    "happy": "happily",
    "sad": "sadly",
    "angry": "angrily",
    "proud": "proudly",
    "not-confident": "without confidence",
    "masculinity": "in a masculine way",
    "masculine": "in a masculine way",
    "feminine": "in a feminine way",
    "childish": "like a child",
    "youthful": "in a youthful way",
    "old": "like an old person",
    "elderly": "like an elderly person",
    "tired": "tiredly",
    "exhausted": "as if exhausted",
    "active": "energetically",
    "musical": "like in a musical",
    "giant": "like a giant",
    "chimpira": "like a thug",
}


def caption(content: str, style: str) -> str:
    """Templated caption of a clip, e.g. ``caption("walk", "old") == "a person walks forward like an old person"``."""
    verb = CONTENT_PHRASES.get(content, content.replace("-", " "))
    manner = STYLE_PHRASES.get(style, f"in a {style.replace('-', ' ')} way")
    return f"a person {verb} {manner}"


def canonical_windows(keypoints: np.ndarray, starts: np.ndarray, frames: int = WINDOW) -> np.ndarray:
    """``(T, 28, 3)`` world keypoints and ``(n,)`` start frames -> ``(n, frames, 28, 3)`` windows, each
    expressed in its own first frame (float32)."""
    out = np.empty((len(starts), frames) + keypoints.shape[1:], dtype=np.float32)
    for i, s in enumerate(starts):
        out[i] = canonicalize(keypoints[s:s + frames])[0]
    return out


@dataclass
class WindowSource:
    """Windows of a set of clips: ``keypoints (T, 28, 3)`` concatenated model-rate world keypoints,
    ``starts``/``lengths (N,)`` per clip, ``captions`` per clip and their ``text_emb (N, 384)``."""

    keypoints: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    captions: list[str]
    text_emb: np.ndarray

    def sample(self, n: int, rng: np.random.Generator, frames: int = WINDOW):
        """``n`` random windows (clips drawn uniformly, then a uniform start): ``(clip ids (n,),
        windows (n, frames, 28, 3))``."""
        clips = rng.integers(0, len(self.starts), n)
        offs = (rng.random(n) * (self.lengths[clips] - frames + 1)).astype(np.int64)
        return clips, canonical_windows(self.keypoints, self.starts[clips] + offs, frames)


def window_source_from_corpus(corpus, indices, embed) -> WindowSource:
    """A :class:`WindowSource` over the corpus clips ``indices`` (a :class:`models.data.corpus.Corpus`);
    ``embed(list[str]) -> (N, 384)`` is the shipped sentence encoder (e.g. ``InstructionEmbeddings``)."""
    indices = np.asarray(indices, dtype=np.int64)
    if len(indices) == 0:
        raise ValueError("no clips for the evaluator: the split is empty")
    kps, starts, lengths, caps = [], [], [], []
    pos = 0
    for i in indices:
        sl = corpus.clip_slice(int(i))
        kps.append(corpus.keypoints[sl])
        starts.append(pos)
        lengths.append(sl.stop - sl.start)
        pos += sl.stop - sl.start
        lab = corpus.labels[int(i)]
        caps.append(caption(lab.content, lab.style))
    unique = sorted(set(caps))
    emb = np.asarray(embed(unique), dtype=np.float32)
    lookup = {c: emb[k] for k, c in enumerate(unique)}
    return WindowSource(np.concatenate(kps), np.array(starts), np.array(lengths), caps,
                        np.stack([lookup[c] for c in caps]).astype(np.float32))


def validation_scores(model, source: WindowSource, *, windows: int = 512, seed: int = 1234) -> dict[str, float]:
    """``m2t`` and ``m2m`` retrieval (galleries of 32) on ``source``'s clips, see the module docstring."""
    rng = np.random.default_rng(seed)
    clips, win = source.sample(windows, rng)
    zm = model.embed_motions(win)
    zt = model.embed_texts(source.text_emb[clips])
    caps = np.array([source.captions[c] for c in clips])
    m2t = []
    for ix in M.gallery_indices(len(clips)):
        sim = M.cosine_similarity_matrix(zm[ix], zt[ix])
        same = caps[ix][:, None] == caps[ix][None, :]
        # the correct item is the best-scoring caption equal to the query's (TMR's thresholded GT)
        gt = np.where(same, sim, -np.inf).max(axis=1)
        sim = np.where(same, -np.inf, sim)
        np.fill_diagonal(sim, gt)
        m2t.append(M.recall_metrics(M.retrieval_ranks(sim), ks=(1, 3)))
    # m2m: two non-overlapping windows per clip (clips of >= 2 windows)
    ok = np.flatnonzero(source.lengths >= 2 * WINDOW)
    pick = rng.choice(ok, min(len(ok), windows // 2), replace=False)
    a_st = source.starts[pick] + (rng.random(len(pick)) * (source.lengths[pick] - 2 * WINDOW + 1)).astype(np.int64)
    gap = (rng.random(len(pick)) * (source.lengths[pick] - (a_st - source.starts[pick]) - 2 * WINDOW + 1)).astype(np.int64)
    b_st = a_st + WINDOW + gap
    za = model.embed_motions(canonical_windows(source.keypoints, a_st))
    zb = model.embed_motions(canonical_windows(source.keypoints, b_st))
    m2m = M.batched_retrieval(za, zb, ks=(1, 3)) if len(pick) >= M.GALLERY else {}
    out = {f"m2t/{k}": v for k, v in _mean_dicts(m2t).items()}
    out.update({f"m2m/{k}": v for k, v in m2m.items()})
    return out


def _mean_dicts(ds):
    return {k: float(np.mean([d[k] for d in ds])) for k in ds[0]}


def train_evaluator(train: WindowSource, val: WindowSource | None, *, steps: int = 1500, batch: int = 128,
                    lr: float = 1e-3, seed: int = 0, threads: int = 1, log_every: int = 250, cfg=None,
                    log=print):
    """Train a :class:`models.evaluator.RetrievalEvaluator` from scratch (deterministic for ``seed`` and
    ``threads``). Returns ``(model, meta)`` with ``meta`` holding the settings, wall time, final loss and
    validation scores."""
    import torch

    from models.evaluator import EvaluatorConfig, RetrievalEvaluator

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = RetrievalEvaluator(cfg or EvaluatorConfig())
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.05)
    t0 = time.time()
    losses = []
    model.train()
    for step in range(1, steps + 1):
        clips, win = train.sample(batch, rng)
        loss = model.contrastive_loss(torch.from_numpy(win), torch.from_numpy(train.text_emb[clips]))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if log and (step % log_every == 0 or step == steps):
            log(f"evaluator step {step}/{steps}  loss {np.mean(losses[-log_every:]):.3f}  {time.time() - t0:.0f}s")
    model.eval()
    meta = {"steps": steps, "batch": batch, "lr": lr, "seed": seed, "threads": threads,
            "train_seconds": round(time.time() - t0, 1), "final_loss": float(np.mean(losses[-100:])),
            "train_clips": int(len(train.starts)), "captions": int(len(set(train.captions)))}
    if val is not None:
        meta["validation"] = validation_scores(model, val)
        meta["val_clips"] = int(len(val.starts))
    return model, meta
