"""Evaluation metrics of the paper's Table 1, as pure numpy functions.

Every function takes plain arrays so it can be unit-tested on constructed cases:

* retrieval (TMR / MotionFix motion-to-motion protocol): :func:`cosine_similarity_matrix`,
  :func:`retrieval_ranks` (ties averaged), :func:`recall_metrics`, :func:`batched_retrieval`
  (galleries of 32, ``np.random.seed(0)`` shuffle, metrics averaged over galleries);
* :func:`frechet_distance` between Gaussian fits of two embedding sets (FID);
* :func:`foot_score`: the DIMOS foot-contact score (velocity term 0.075 m/s, height term 0.05 m),
  Y-up metres, ``h = 1 / fps``;
* :func:`diversity`: Guo et al.'s average L2 distance over 300 random pairs;
* :func:`mean_ci95`: mean and 95% confidence half-width over evaluation runs
  (``1.96 * std / sqrt(n)``, population std, as Guo et al.'s ``get_metric_statistics``).
"""
from __future__ import annotations

import numpy as np

#: Gallery size of the MotionFix "batches" protocol.
GALLERY = 32
#: Keypoint slots of the DIMOS foot joints (left_ankle, left_foot, right_ankle, right_foot);
#: the first 22 keypoint slots equal the SMPL-X joint indices, so these are SMPL-X 7, 10, 8, 11.
FOOT_KEYPOINTS = (7, 10, 8, 11)


def cosine_similarity_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N, D)`` x ``(M, D)`` embeddings -> ``(N, M)`` cosine similarities (rows L2-normalised)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    return a @ b.T


def retrieval_ranks(sim: np.ndarray) -> np.ndarray:
    """0-based rank of the correct item for each query of a square ``(N, N)`` similarity matrix.

    Row ``i`` is query ``i``; its correct gallery item is column ``i``. The rank is the number of
    gallery items strictly more similar than the correct one, plus half the number of *other*
    items exactly as similar (ties averaged, TMR's ``break_ties="averaging"``). Returns ``(N,)``
    float64."""
    sim = np.asarray(sim, dtype=np.float64)
    if sim.ndim != 2 or sim.shape[0] != sim.shape[1]:
        raise ValueError(f"retrieval needs a square similarity matrix, got shape {sim.shape}")
    gt = np.diag(sim)[:, None]
    better = (sim > gt).sum(axis=1)
    ties = (sim == gt).sum(axis=1) - 1  # the correct item itself is not a tie
    return better + ties / 2.0


def recall_metrics(ranks: np.ndarray, ks=(1, 2, 3, 5, 10)) -> dict[str, float]:
    """Metrics from 0-based ranks: ``R@k`` in percent (rank < k), ``MedR`` and ``AvgR`` (1-based)."""
    ranks = np.asarray(ranks, dtype=np.float64)
    out = {f"R@{k}": 100.0 * float(np.mean(ranks < k)) for k in ks}
    out["MedR"] = float(np.median(ranks) + 1.0)
    out["AvgR"] = float(np.mean(ranks) + 1.0)
    return out


def gallery_indices(n: int, gallery: int = GALLERY, seed: int = 0) -> list[np.ndarray]:
    """The MotionFix batches protocol's galleries over ``n`` items (in their sorted key order):
    shuffle ``arange(n)`` with ``np.random.seed(seed)`` and cut ``n // gallery`` galleries (the
    remainder is dropped)."""
    if n < gallery:
        raise ValueError(f"need at least {gallery} test items for one retrieval gallery, got {n}")
    idx = np.arange(n)
    np.random.RandomState(seed).shuffle(idx)  # same stream as np.random.seed(seed); shuffle
    return [idx[gallery * i: gallery * (i + 1)] for i in range(n // gallery)]


def batched_retrieval(query_emb: np.ndarray, generated_emb: np.ndarray, *, gallery: int = GALLERY,
                      seed: int = 0, ks=(1, 2, 3, 5, 10)) -> dict[str, float]:
    """Motion-to-motion retrieval averaged over galleries of ``gallery`` items.

    ``query_emb`` ``(N, D)``: the source motions (edited-to-source, E2S) or the targets
    (edited-to-target, E2T); ``generated_emb`` ``(N, D)``: the edited motions, item ``i`` made
    from test case ``i``. Within each gallery the similarity matrix is queries x generated
    (MotionFix's ``get_sim_matrix(A, generated)``) and metrics are averaged over galleries."""
    q = np.asarray(query_emb)
    g = np.asarray(generated_emb)
    if q.shape != g.shape:
        raise ValueError(f"query and generated embeddings differ in shape: {q.shape} vs {g.shape}")
    per = [recall_metrics(retrieval_ranks(cosine_similarity_matrix(q[ix], g[ix])), ks)
           for ix in gallery_indices(len(q), gallery, seed)]
    return {k: float(np.mean([m[k] for m in per])) for k in per[0]}


def _psd_sqrt(m: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh((m + m.T) / 2.0)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance between Gaussian fits of ``(N, D)`` and ``(M, D)`` embeddings (FID).

    ``|mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a S_b)^(1/2))`` with unbiased covariances; the trace
    of the matrix square root is computed as ``tr((S_a^(1/2) S_b S_a^(1/2))^(1/2))``, which is
    exact for PSD matrices and needs only symmetric eigendecompositions."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or len(a) < 2 or len(b) < 2:
        raise ValueError(f"FID needs two (N>=2, D) embedding sets of equal D, got {a.shape} and {b.shape}")
    mu_a, mu_b = a.mean(0), b.mean(0)
    s_a, s_b = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    s_a, s_b = np.atleast_2d(s_a), np.atleast_2d(s_b)
    root_a = _psd_sqrt(s_a)
    cross = root_a @ s_b @ root_a
    tr_cross = float(np.sum(np.sqrt(np.clip(np.linalg.eigvalsh((cross + cross.T) / 2.0), 0.0, None))))
    fid = float(np.sum((mu_a - mu_b) ** 2) + np.trace(s_a) + np.trace(s_b) - 2.0 * tr_cross)
    return max(fid, 0.0)  # identical sets give a tiny negative rounding residue


def foot_score(positions: np.ndarray, fps: float, *, foot_joints=FOOT_KEYPOINTS, up_axis: int = 1,
               speed_threshold: float = 0.075, height_threshold: float = 0.05,
               floor: float = 0.0) -> float:
    """DIMOS foot-contact score of one motion (higher is better, 1 = always a planted foot).

    ``positions`` ``(F, J, 3)`` world metres (Y-up by default), ``F >= 3``, sampled at ``fps``
    (``h = 1 / fps``). ``foot_joints`` index the left/right ankle and foot in ``J`` (default: the
    28-keypoint slots). Per frame ``t`` in ``1..F-2``: ``v = min_j |p[t+1] - p[t-1]| / 2h``,
    ``s_v = max(v - 0.075 m/s, 0)``, ``s_h = max(|min_j (height_j - floor)| - 0.05 m, 0)``; the
    score is the mean of ``exp(-s_v) exp(-s_h)``."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[0] < 3 or p.shape[2] != 3:
        raise ValueError(f"foot_score needs (F>=3, J, 3) positions, got {p.shape}")
    feet = p[:, list(foot_joints), :]
    h = 1.0 / float(fps)
    speed = np.linalg.norm(feet[2:] - feet[:-2], axis=-1) / (2.0 * h)  # (F-2, 4)
    s_v = np.clip(speed.min(axis=-1) - speed_threshold, 0.0, None)
    s_h = np.clip(np.abs((feet[:, :, up_axis] - floor).min(axis=-1)) - height_threshold, 0.0, None)
    return float(np.mean(np.exp(-s_v) * np.exp(-s_h[1:-1])))


def diversity(emb: np.ndarray, rng: np.random.Generator, num_pairs: int = 300) -> float:
    """Guo et al.'s diversity: mean L2 distance between ``num_pairs`` random pairs of ``(N, D)``
    embeddings (two index sets drawn without replacement; ``num_pairs`` is capped at ``N``)."""
    emb = np.asarray(emb, dtype=np.float64)
    n = len(emb)
    if n < 2:
        raise ValueError(f"diversity needs at least 2 embeddings, got {n}")
    k = min(num_pairs, n)
    first = rng.choice(n, k, replace=False)
    second = rng.choice(n, k, replace=False)
    return float(np.linalg.norm(emb[first] - emb[second], axis=1).mean())


def mean_ci95(values) -> tuple[float, float]:
    """``(mean, half-width)`` of the 95% confidence interval over runs: ``1.96 * std / sqrt(n)``."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("mean_ci95 needs at least one value")
    return float(v.mean()), float(1.96 * v.std() / np.sqrt(v.size))
