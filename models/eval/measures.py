"""Issue 11's measures, as pure numpy functions on keypoint arrays (``(..., F, 28, 3)`` metres, Y-up).

* :func:`root_cm` / :func:`pose_cm`: the Err and Moved columns split into the pelvis's path (root) and the
  body relative to the pelvis (pose); :func:`keeps_root`: cases whose target leaves the root where it was;
* :func:`legs_moved_cm`, :func:`end_distance_m`: what an arm edit does to a captured walk in world space;
* :func:`wrist_swing`: a wave's side-to-side wrist swing, frequency (Hz) and amplitude (cm);
* :func:`named_side`, :func:`arm_change_cm`: left/right accuracy (the named side's arm is the one that changes);
* :func:`part_accuracy`: the part head's accuracy against the triplets' part labels;
* :func:`ratio_ci95`: mean and 95 % half-width of a ratio of per-run values.

Everything is measured in the frames the caller passes: canonical sequences (each case in its first
frame) for the test cases, world space for the captured walks.
"""
from __future__ import annotations

import re

import numpy as np

from motionrefit_addon.core.canonical import heading, yaw_matrix
from motionrefit_addon.core.skeleton import EDIT_PARTS, KEYPOINT_NAMES

_K = {n: i for i, n in enumerate(KEYPOINT_NAMES)}
#: leg keypoints (hips, knees, ankles, feet)
LEG_KEYPOINTS = tuple(EDIT_PARTS["legs"])
#: the keypoints of an arm measured relative to its shoulder (the distal ones: elbow, wrist, knuckles)
ARM_DISTAL = {side: tuple(_K[f"{side}_{n}"] for n in ("elbow", "wrist", "index1", "ring1")) for side in ("left", "right")}
SHOULDER = {side: _K[f"{side}_shoulder"] for side in ("left", "right")}
WRIST = {side: _K[f"{side}_wrist"] for side in ("left", "right")}
_SIDE = re.compile(r"(?<![A-Za-z])(left|right)(?![A-Za-z])", re.IGNORECASE)


# -- Err / Moved, root and pose ----------------------------------------------------------------------
def keypoint_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean distance (cm) over frames and all 28 keypoints, per case: ``(..., F, 28, 3)`` -> ``(...)``."""
    return 100.0 * np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1).mean(axis=(-1, -2))


def root_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean distance (cm) over frames between the two motions' pelvis positions, per case (the root's path
    in the frame the keypoints are in)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return 100.0 * np.linalg.norm(a[..., 0, :] - b[..., 0, :], axis=-1).mean(axis=-1)


def pose_cm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean distance (cm) over frames and the 27 non-pelvis keypoints of the pelvis-relative positions, per
    case: how differently the body is posed around its pelvis, wherever the pelvis is."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ra = a[..., 1:, :] - a[..., :1, :]
    rb = b[..., 1:, :] - b[..., :1, :]
    return 100.0 * np.linalg.norm(ra - rb, axis=-1).mean(axis=(-1, -2))


def keeps_root(source: np.ndarray, target: np.ndarray, threshold_cm: float = 1.0) -> np.ndarray:
    """``(n,)`` bool: cases whose target's pelvis stays within ``threshold_cm`` (mean over frames) of the
    source's, i.e. the instruction does not move the root (e.g. "raise the left arm higher")."""
    return root_cm(target, source) < threshold_cm


# -- captured walks in world space -------------------------------------------------------------------
def legs_moved_cm(edited: np.ndarray, source: np.ndarray) -> float:
    """Mean world-space distance (cm) of the leg keypoints between an edit and its source, over frames:
    ``(F, 28, 3)`` each, frame-aligned. A walk whose pace or path changes moves its legs even when their
    pose is the same."""
    e = np.asarray(edited, np.float64)[:, list(LEG_KEYPOINTS)]
    s = np.asarray(source, np.float64)[:, list(LEG_KEYPOINTS)]
    return float(100.0 * np.linalg.norm(e - s, axis=-1).mean())


def end_distance_m(kp: np.ndarray) -> float:
    """Ground-plane distance (m) of the pelvis at the last frame from where it started."""
    kp = np.asarray(kp, np.float64)
    d = kp[-1, 0] - kp[0, 0]
    return float(np.hypot(d[0], d[2]))


def _smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Moving average over ``width`` frames (edges held), same length."""
    if width <= 1 or len(x) < 2:
        return x
    pad = width // 2
    xp = np.pad(x, (pad, width - 1 - pad), mode="edge")
    return np.convolve(xp, np.ones(width) / width, mode="valid")


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """``[start, stop)`` of the longest run of True (``(0, 0)`` if none)."""
    best, start = (0, 0), None
    for i, v in enumerate(np.append(mask, False)):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    return best


def wrist_swing(kp: np.ndarray, side: str, fps: float, *, band: tuple[float, float] = (0.5, 4.0),
                wave_band: tuple[float, float] | None = None, raised_margin_m: float = 0.10,
                min_seconds: float = 1.5) -> dict:
    """The side-to-side swing of the ``side`` wrist (a wave), from world keypoints ``(F, 28, 3)`` at ``fps``.

    Signal: the wrist's offset from its shoulder along the body's left-right axis (the heading of each frame,
    smoothed over 1 s, so walking turns do not count). Segment: the longest run of frames with the wrist
    raised (above the shoulder minus ``raised_margin_m``) if it lasts ``min_seconds``, else the whole clip
    (``raised`` False). The linear trend is removed; **frequency** = the peak of the Hann-windowed power
    spectrum within ``band`` (Hz); **amplitude** = sqrt(2) x the RMS of the signal band-passed to ``band``
    (cm): the half-swing of the equivalent sinusoid (a swing 8 cm to each side is 8 cm). With ``wave_band``
    (Hz), also **wave_band_cm**: the same amplitude of the signal band-passed to ``wave_band`` only, the swing
    at a wave's own frequency (slow arm motion, which ``amplitude_cm`` also counts, left out).
    Returns ``{"frequency_hz", "amplitude_cm", "raised", "seconds"}`` (+ ``"wave_band_cm"``)."""
    if side not in WRIST:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    kp = np.asarray(kp, np.float64)
    if kp.ndim != 3 or kp.shape[0] < 8:
        raise ValueError(f"wrist_swing needs (F>=8, 28, 3) keypoints, got {kp.shape}")
    h = _smooth(np.unwrap(heading(kp)), max(1, int(round(fps))))
    rel = kp[:, WRIST[side]] - kp[:, SHOULDER[side]]
    lateral = np.einsum("fij,fj->fi", yaw_matrix(-h), rel)[:, 0]   # body frame: +x = the body's left
    lo, hi = _longest_run(rel[:, 1] > -raised_margin_m)
    raised = (hi - lo) >= min_seconds * fps
    seg = lateral[lo:hi] if raised else lateral
    t = np.arange(len(seg)) / fps
    seg = seg - np.polyval(np.polyfit(t, seg, 1), t)
    n_fft = 8 * len(seg)
    freqs = np.fft.rfftfreq(n_fft, 1.0 / fps)
    power = np.abs(np.fft.rfft(seg * np.hanning(len(seg)), n=n_fft)) ** 2
    inband = (freqs >= band[0]) & (freqs <= band[1])
    if not inband.any():
        raise ValueError(f"a {len(seg) / fps:.1f} s segment at {fps} fps cannot resolve the band {band} Hz")
    freq = float(freqs[inband][np.argmax(power[inband])])
    spec = np.fft.rfft(seg)
    f_plain = np.fft.rfftfreq(len(seg), 1.0 / fps)

    def amplitude_cm(lo_hi: tuple[float, float]) -> float:
        """sqrt(2) x the RMS (cm) of ``seg`` band-passed to ``lo_hi`` (Hz): the equivalent sinusoid's amplitude."""
        passed = np.fft.irfft(np.where((f_plain < lo_hi[0]) | (f_plain > lo_hi[1]), 0.0, spec), n=len(seg))
        return float(100.0 * np.sqrt(2.0) * np.sqrt(np.mean(passed ** 2)))

    out = {"frequency_hz": freq, "amplitude_cm": amplitude_cm(band), "raised": bool(raised), "seconds": len(seg) / fps}
    if wave_band is not None:
        out["wave_band_cm"] = amplitude_cm(wave_band)
    return out


# -- left / right ------------------------------------------------------------------------------------
def named_side(text: str) -> str | None:
    """``"left"`` / ``"right"`` when the instruction names exactly one side (any number of times), else
    ``None`` (no side, or both)."""
    sides = {m.group(1).lower() for m in _SIDE.finditer(text)}
    return sides.pop() if len(sides) == 1 else None


def arm_change_cm(edited: np.ndarray, source: np.ndarray, side: str) -> np.ndarray:
    """How much the ``side`` arm changes (cm), per case: the mean distance over frames of its elbow, wrist
    and knuckle keypoints relative to its shoulder, each motion turned into its own heading per frame (so a
    turn or a drift of the whole body is not an arm change). ``(..., F, 28, 3)`` -> ``(...)``."""
    def local(kp):
        kp = np.asarray(kp, np.float64)
        rel = kp[..., list(ARM_DISTAL[side]), :] - kp[..., SHOULDER[side]:SHOULDER[side] + 1, :]
        rot = yaw_matrix(-heading(kp))                                # (..., F, 3, 3)
        return np.einsum("...ij,...kj->...ki", rot, rel)
    return 100.0 * np.linalg.norm(local(edited) - local(source), axis=-1).mean(axis=(-1, -2))


def side_correct(edited: np.ndarray, source: np.ndarray, sides: list[str]) -> np.ndarray:
    """``(n,)`` bool: the named side's arm (``sides[i]`` in left/right) changes more than the other arm."""
    left = arm_change_cm(edited, source, "left")
    right = arm_change_cm(edited, source, "right")
    named = np.array([s == "left" for s in sides])
    return np.where(named, left > right, right > left)


# -- part head -----------------------------------------------------------------------------------------
def part_accuracy(probabilities: np.ndarray, labels: np.ndarray, threshold: float = 0.5,
                  names: tuple[str, ...] = tuple(EDIT_PARTS)) -> dict[str, float]:
    """Accuracy (%) of predicted part probabilities ``(n, P)`` against 0/1 labels ``(n, P)``: ``exact``
    (every part right), ``mean`` (over parts and cases) and one entry per part name."""
    p = np.asarray(probabilities, np.float64)
    y = np.asarray(labels) > 0.5
    if p.shape != y.shape or p.ndim != 2 or p.shape[1] != len(names):
        raise ValueError(f"part probabilities {p.shape} and labels {y.shape} must both be (n, {len(names)})")
    if not (np.isfinite(p).all() and p.min() >= 0.0 and p.max() <= 1.0):
        raise ValueError("part probabilities must lie in [0, 1] (the part head returns probabilities, not logits)")
    hit = (p > threshold) == y
    out = {"exact": 100.0 * float(hit.all(axis=1).mean()), "mean": 100.0 * float(hit.mean())}
    out.update({name: 100.0 * float(hit[:, k].mean()) for k, name in enumerate(names)})
    return out


def ratio_ci95(numerators, denominators) -> tuple[float, float]:
    """Mean and 95 % half-width over runs of ``numerator / denominator`` (per-run ratios)."""
    from .metrics import mean_ci95

    num = np.asarray(numerators, np.float64)
    den = np.asarray(denominators, np.float64)
    return mean_ci95(num / den)
