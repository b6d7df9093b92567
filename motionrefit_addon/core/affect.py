"""Affect: which body parts an edit may change; every other part follows the source exactly.

The choices (:data:`CHOICES`, the ``affect`` setting of :class:`~core.settings.EditSettings`):

===============  ================================================================
``auto``         (default) decided from the instruction, see below
``whole_body``   every part free: nothing is locked
``left_arm``     the left arm (collar to fingers)
``right_arm``    the right arm
``both_arms``    both arms
``upper_body``   both arms, the spine, neck and head
``legs``         the legs and the root (the pelvis's path, heading and height)
``head_torso``   the spine, neck and head
===============  ================================================================

The parts are :data:`~core.skeleton.EDIT_PARTS` (keypoints) and :data:`~core.skeleton.EDIT_PART_JOINTS`
(joint rotations). Legs and root always go together (:func:`closed_parts`): held legs need the source's pelvis
under them, and an edit of the root moves the legs. A part outside the chosen set is held twice:

* **while sampling** (:func:`hold_denoise_fn`, MDM's inpainting rule): every step's x0 prediction is the source
  on the held keypoints' feature channels, so the model generates the free parts around the source's held ones;
  the coordinator's gradient is zeroed there too (:func:`hold_coordinator_grad_fn`). Both wrap the sampler's
  network functions and work on any leading batch dimension;
* **after the fit, at the clip's own rate** (:func:`core.fit.fit_rotations` with ``hold_joints``): the held
  joints get the source's own local rotations (and, with the root held, its root positions), and the free
  joints are fitted below them, so the held bones equal the source exactly at every frame.

**Auto.** :class:`WordRule`, a transparent rule read from ``affect_words.json`` next to this module (words ->
parts; its ``about`` says how it is read), decides for every weights. Weights with a part head (model v2, manifest
role ``part_head``: ``text (B, 384) -> (B, 5)`` probabilities in the order of ``constants.edit_parts``, else
:data:`EDIT_PARTS`'s) also free each part whose probability is at least :data:`WIDEN_THRESHOLD` (a part is free
when either frees it), except when the instruction names a half of the body ("below the waist", "upper body"):
then the edit is exactly that half. When Auto frees every part (a style, "walk like an old man") nothing is
locked.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from .skeleton import EDIT_PART_JOINTS, EDIT_PARTS, NUM_JOINTS, NUM_KEYPOINTS

PARTS: tuple[str, ...] = tuple(EDIT_PARTS)
#: choice -> (label shown in the panel, the free parts; ``None``: decided from the instruction)
CHOICES: dict[str, tuple[str, tuple[str, ...] | None]] = {
    "auto": ("Auto", None),
    "whole_body": ("Whole body", PARTS),
    "left_arm": ("Left arm", ("left_arm",)),
    "right_arm": ("Right arm", ("right_arm",)),
    "both_arms": ("Both arms", ("left_arm", "right_arm")),
    "upper_body": ("Upper body", ("left_arm", "right_arm", "head_torso")),
    "legs": ("Legs", ("legs", "root")),
    "head_torso": ("Head and torso", ("head_torso",)),
}
DEFAULT_AFFECT = "auto"
#: a part head's probability from which it predicts a part changes (its accuracy, ``parts_from_probabilities``)
PART_THRESHOLD = 0.5
#: the probability from which Auto lets the part head free a part that the word rule leaves held. Chosen on the
#: validation split's 512 triplets (step-74250's head): at 0.7 Auto frees exactly the changed parts of 75.4 % of
#: body-part instructions (0.5: 70.1 %) with no more wrong locks in any kind (adjustment 0 % at both; 0.9: 3.3 %).
#: Rechecked with step-93000's head: 74.9 % at 0.7 (0.5: 70.1 %; 0.8: 75.4 % but adjustment wrong locks 3.3 %).
#: Re-chosen for step-100000's head (shipped): 0.65, the highest with no wrong locks in any kind (72.5 % exact;
#: 0.5: 70.1 %; 0.7: 74.9 % but adjustment wrong locks 0 -> 2.2 %)
WIDEN_THRESHOLD = 0.65
#: where a part's choice came from
SOURCES = ("choice", "part_head+word_rule", "word_rule")
WORD_RULE_FILE = Path(__file__).with_name("affect_words.json")


def closed_parts(parts: Iterable[str]) -> tuple[str, ...]:
    """``parts`` in :data:`PARTS` order with legs and root together (either one brings the other).
    Raises ``ValueError`` for an unknown part name."""
    chosen = set(parts)
    unknown = chosen - set(PARTS)
    if unknown:
        raise ValueError(f"unknown body part(s) {', '.join(sorted(unknown))} (known: {', '.join(PARTS)})")
    if chosen & {"legs", "root"}:
        chosen |= {"legs", "root"}
    return tuple(p for p in PARTS if p in chosen)


def held_keypoints(held: Iterable[str]) -> np.ndarray:
    """``(28,)`` bool: the keypoints of the ``held`` parts."""
    mask = np.zeros(NUM_KEYPOINTS, dtype=bool)
    for part in held:
        mask[list(EDIT_PARTS[part])] = True
    return mask


def held_joints(held: Iterable[str]) -> np.ndarray:
    """``(55,)`` bool: the joints whose local rotations belong to the ``held`` parts (the pelvis for root)."""
    mask = np.zeros(NUM_JOINTS, dtype=bool)
    for part in held:
        mask[list(EDIT_PART_JOINTS[part])] = True
    return mask


# ----------------------------------------------------------------------------------------------
# The hold while sampling (the network functions of core.sampler, wrapped)
# ----------------------------------------------------------------------------------------------
def hold_denoise_fn(denoise_fn: Callable, keep_keypoints: np.ndarray, schedule, prediction: str) -> Callable:
    """Wrap a denoiser so that its prediction on ``keep_keypoints (28,)`` is the source: MDM's inpainting
    (x0 := source outside the free parts at every step). ``original`` is the source window's features in the
    window's canonical frame (the same frame as ``x_t`` for the first window, and for every window while the
    root and legs are held). Any leading batch dimension (cond/uncond rows, several seeds or cases at once).
    ``prediction``: the network's output kind, ``"x0"`` or ``"eps"`` (then the eps that gives the source)."""
    keep = np.repeat(np.asarray(keep_keypoints, dtype=bool), 3)  # (84,)

    def fn(x_t, original, t, text, progress):
        out = np.array(denoise_fn(x_t, original, t, text, progress), dtype=np.float32)
        if prediction == "x0":
            out[..., keep] = np.asarray(original)[..., keep]
        else:
            eps = schedule.eps_from_x0(np.asarray(x_t, np.float64), np.asarray(t).astype(np.int64),
                                       np.asarray(original, np.float64))
            out[..., keep] = eps[..., keep]
        return out

    return fn


def hold_coordinator_grad_fn(coordinator_grad_fn: Callable, keep_keypoints: np.ndarray) -> Callable:
    """Wrap a coordinator gradient function so that it never moves the ``keep_keypoints (28,)`` channels."""
    keep = np.repeat(np.asarray(keep_keypoints, dtype=bool), 3)

    def fn(x, t):
        score, grad = coordinator_grad_fn(x, t)
        grad = np.array(grad, dtype=np.float32)
        grad[..., keep] = 0.0
        return score, grad

    return fn


# ----------------------------------------------------------------------------------------------
# Auto: the part head, or the word rule
# ----------------------------------------------------------------------------------------------
def _phrase_pattern(words: Iterable[str]) -> re.Pattern:
    alternatives = sorted({" ".join(str(w).lower().split()) for w in words}, key=len, reverse=True)
    body = "|".join(re.escape(w).replace(r"\ ", r"\s+") for w in alternatives if w)
    return re.compile(rf"(?<![a-z0-9])(?:{body})(?![a-z0-9])" if body else r"(?!x)x")


@dataclass(frozen=True)
class _Rule:
    pattern: re.Pattern
    parts: tuple[str, ...]
    unless: tuple[str, ...] = ()


class WordRule:
    """Words -> free parts, read from a JSON file (default :data:`WORD_RULE_FILE`; its ``about`` entry says
    how it is read). ``WordRule()(instruction) -> (free parts, reason)``."""

    def __init__(self, path: str | Path | None = None):
        self.path = Path(path) if path is not None else WORD_RULE_FILE
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
            self.version = int(data.get("version", 1))
            self.scopes = [self._rule(r) for r in data.get("scopes", [])]
            self.whole_body = _phrase_pattern(data.get("whole_body", []))
            self.rules = [self._rule(r) for r in data.get("parts", [])]
        except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
            raise ValueError(f"{self.path}: not a valid Affect word rule ({exc}); reinstall the extension "
                             f"or fix the file (its 'about' entry describes the format)") from None

    @staticmethod
    def _rule(entry: dict) -> _Rule:
        return _Rule(_phrase_pattern(entry["words"]), closed_parts(entry["parts"]),
                     tuple(closed_parts(entry.get("unless", ()))))

    def scope(self, instruction: str) -> tuple[tuple[str, ...], str] | None:
        """``(parts, reason)`` when ``instruction`` names a half of the body (the file's ``scopes``: "below the
        waist", "upper body"): the edit is exactly that half (every half it names). ``None`` otherwise."""
        text = " ".join(str(instruction).lower().split())
        scoped = [r for r in self.scopes if r.pattern.search(text)]
        if not scoped:
            return None
        parts = closed_parts(p for r in scoped for p in r.parts)
        return parts, "names a half of the body: " + ", ".join(r.pattern.search(text).group(0) for r in scoped)

    def __call__(self, instruction: str) -> tuple[tuple[str, ...], str]:
        scoped = self.scope(instruction)
        if scoped is not None:
            return scoped
        text = " ".join(str(instruction).lower().split())
        cue = self.whole_body.search(text)
        if cue:
            return PARTS, f"'{cue.group(0)}' changes the whole motion"
        found: set[str] = set()
        words = []
        for rule in self.rules:
            hit = rule.pattern.search(text)
            if hit is None or (rule.unless and found & set(rule.unless)):
                continue
            found.update(rule.parts)
            words.append(hit.group(0))
        if not found:
            return PARTS, "no body-part word: the whole body is free"
        return closed_parts(found), "words: " + ", ".join(words)


class PartHead:
    """A part head ONNX session: ``PartHead(session, order)(text (B, 384)) -> (B, 5)`` probabilities in
    :data:`PARTS` order (``order``: the head's column names, the manifest's ``constants.edit_parts``)."""

    def __init__(self, session, order: Iterable[str] | None = None, where: str = "the part head"):
        self.session = session
        self._input = session.get_inputs()[0].name
        self._output = session.get_outputs()[0].name
        order = list(order) if order is not None else list(PARTS)
        if sorted(order) != sorted(PARTS):
            raise ValueError(f"{where}: constants.edit_parts {order} is not a permutation of {list(PARTS)}")
        self.columns = [order.index(name) for name in PARTS]

    def __call__(self, text: np.ndarray) -> np.ndarray:
        text = np.ascontiguousarray(np.asarray(text, np.float32).reshape(-1, np.shape(text)[-1]))
        out = np.asarray(self.session.run([self._output], {self._input: text})[0], np.float64)
        if out.ndim != 2 or out.shape[1] != len(PARTS) or not np.isfinite(out).all():
            raise ValueError(f"the part head returned {out.shape} values (or non-finite ones); expected "
                             f"({text.shape[0]}, {len(PARTS)}) probabilities: reinstall the weights")
        return out[:, self.columns]


def parts_from_probabilities(probabilities: np.ndarray, threshold: float = PART_THRESHOLD) -> tuple[str, ...]:
    """The free parts of one ``(5,)`` probability row (:data:`PARTS` order), closed (:func:`closed_parts`)."""
    p = np.asarray(probabilities, np.float64).reshape(len(PARTS))
    return closed_parts(name for name, v in zip(PARTS, p) if v >= threshold)


@dataclass(frozen=True)
class Affect:
    """What an edit may change: ``choice`` (a :data:`CHOICES` key), ``parts`` (the free parts, closed),
    ``source`` (``"choice"``, ``"part_head+word_rule"`` (a part is free when either frees it, or exactly the half
    of the body the instruction names) or ``"word_rule"``
    (weights without a part head)), the part head's ``probabilities``
    (``{part: p}``) or the word rule's ``reason`` when Auto decided."""

    choice: str
    parts: tuple[str, ...]
    source: str
    probabilities: dict | None = None
    reason: str = ""

    @property
    def held(self) -> tuple[str, ...]:
        """The parts that follow the source exactly."""
        return tuple(p for p in PARTS if p not in self.parts)

    @property
    def locks_anything(self) -> bool:
        return bool(self.held)

    def as_dict(self) -> dict:
        d = {"choice": self.choice, "parts": list(self.parts), "held": list(self.held), "source": self.source}
        if self.probabilities is not None:
            d["probabilities"] = {k: round(float(v), 4) for k, v in self.probabilities.items()}
        if self.reason:
            d["reason"] = self.reason
        return d


def _key(text: str) -> str:
    return "_".join(text.lower().replace("-", " ").replace("_", " ").split())


_CHOICE_KEYS = {**{_key(label): c for c, (label, _) in CHOICES.items()}, **{_key(c): c for c in CHOICES}}


def choice_id(value) -> str | None:
    """The :data:`CHOICES` key ``value`` names (the key or the label, any case, ``-``/``_``/spaces alike:
    ``"Both arms"``, ``"both-arms"``, ``"head_torso"``, ``"Head and torso"``), else ``None``."""
    return _CHOICE_KEYS.get(_key(value)) if isinstance(value, str) else None


#: how a part reads in the panel and in messages
PART_LABELS = {"left_arm": "left arm", "right_arm": "right arm", "legs": "legs", "head_torso": "head and torso",
               "root": "root"}


def describe_parts(parts: Iterable[str]) -> str:
    """The free parts in words, short enough for the panel: the name of the choice with exactly these parts
    (``"right arm"``, ``"both arms"``, ``"upper body"``, ``"legs"``, ``"whole body"``: nothing locked), else
    the parts listed (``"right arm, head and torso"``, ``"left arm, legs and root"``)."""
    parts = closed_parts(parts)
    for label, fixed in CHOICES.values():
        if fixed is not None and closed_parts(fixed) == parts:
            return label.lower()
    names = [PART_LABELS[p] for p in parts if p not in ("legs", "root")]
    if "legs" in parts:
        names.append("legs and root")
    return ", ".join(names)


def check_choice(choice) -> str:
    """The :data:`CHOICES` key ``choice`` names (:func:`choice_id`), else ``ValueError`` listing them."""
    found = choice_id(choice)
    if found is None:
        raise ValueError(f"affect must be one of {', '.join(CHOICES)}, got {choice!r}")
    return found


def resolve_affect(choice: str, instruction: str, *, embedding: np.ndarray | None = None,
                   part_head: PartHead | None = None, word_rule: WordRule | None = None) -> Affect:
    """The parts an edit may change. An explicit ``choice`` is its parts; ``"auto"`` frees what ``word_rule``
    (default: the shipped rule) frees and, when ``part_head`` is given (with the instruction's ``embedding
    (384,)``), what the part head frees as well."""
    choice = check_choice(choice)
    fixed = CHOICES[choice][1]
    if fixed is not None:
        return Affect(choice, closed_parts(fixed), "choice")
    rule = word_rule if word_rule is not None else default_word_rule()
    parts, reason = rule(instruction)
    if part_head is not None:
        if embedding is None:
            raise ValueError("Affect = Auto with a part head needs the instruction's text embedding")
        probs = part_head(np.asarray(embedding, np.float32)[None])[0]
        probabilities = dict(zip(PARTS, map(float, probs)))
        if rule.scope(instruction) is not None:
            # The instruction names a half of the body ("restyle just the body above the waist"): the edit is
            # exactly that half, and the head does not widen it. Step-74250's head frees the legs at p >= 0.9 for
            # most "above the waist" test instructions: widened by it, Auto freed a part the target keeps on 52 %
            # of the 64 style test cases (exact 48 %); as named, 17 % (exact 83 %), with no more wrong locks (0 %).
            return Affect(choice, parts, "part_head+word_rule", probabilities=probabilities,
                          reason=reason + " (exactly that half: the part head does not widen it)")
        # Otherwise a part is free when the part head *or* the word rule frees it: a wrong lock (a part the
        # instruction needs, held) is the costly mistake, and step-74250's head alone makes it on 27 % of the 64
        # body-part and 20 % of the 64 style test cases; together with the rule, 8 % and 0 % (models.eval cases).
        head = parts_from_probabilities(probs, WIDEN_THRESHOLD)
        return Affect(choice, closed_parts(set(head) | set(parts)), "part_head+word_rule",
                      probabilities=probabilities, reason=reason)
    return Affect(choice, parts, "word_rule", reason=reason)


_DEFAULT_RULE: WordRule | None = None


def default_word_rule() -> WordRule:
    """The shipped :class:`WordRule` (read once)."""
    global _DEFAULT_RULE
    if _DEFAULT_RULE is None:
        _DEFAULT_RULE = WordRule()
    return _DEFAULT_RULE
