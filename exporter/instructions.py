"""The fixed set of 50 instructions every text-encoder parity check runs on.

Varied on purpose: short and long, imperative and descriptive, body-part edits and styles,
near-empty strings (one character, stray whitespace, punctuation only; ``" "`` itself is
checked at graph level because :class:`TextEncoder` refuses blank text), texts longer than
the 128-token limit (they are truncated), non-ASCII (German, French, Japanese, Chinese,
Cyrillic), emoji, digits and mixed case. Never reorder or edit an entry without re-running
``python -m exporter check``: reports quote figures over exactly this list.
"""
from __future__ import annotations

_LONG_BASE = (
    "walk forward slowly while waving the right hand above the head, then turn around to the left, "
    "crouch down, pick something up from the floor with both hands, stand up again, look over the "
    "left shoulder, take three quick steps backwards, raise both arms to shoulder height and finally "
    "jump on the spot twice before bowing politely to the audience"
)

PARITY_INSTRUCTIONS: tuple[str, ...] = (
    "wave with the right hand",
    "raise the left arm",
    "kick with the right leg",
    "walk like a zombie",
    "jump",
    "a",
    ".",
    "?!",
    "  walk  ",
    "\tturn left\n",
    "put both hands on the hips",
    "look up at the sky",
    "bend forward and touch the toes",
    "punch with the left fist twice",
    "clap the hands above the head",
    "walk more happily",
    "make the walk look tired",
    "do it angrily",
    "sit down on a chair",
    "stand on one leg",
    "the person waves hello with their right hand while walking",
    "replace the arm motion with drinking from a cup",
    "cross the arms in front of the chest",
    "swing the arms wider",
    "lower the head",
    "move the right foot further to the side",
    "step over an obstacle with the left leg",
    "scratch the head with the left hand",
    "hold a phone to the right ear",
    "WAVE WITH THE RIGHT HAND",
    "Wave With The Right Hand!!!",
    "raise the arm 90 degrees, 3 times",
    "winke mit der rechten Hand",
    "lève le bras gauche",
    "走る",
    "右手を振る",
    "挥动右手",
    "подними левую руку",
    "wave 👋",
    "🙂🙂🙂",
    "dance 💃 like nobody is watching 🎶",
    "naïve café-style strut",
    "x" * 300,
    _LONG_BASE,
    _LONG_BASE + " " + _LONG_BASE,
    " ".join(["left"] * 200),
    "arm",
    "legs",
    "the upper body leans back while the lower body keeps walking forward at the same pace",
    "spin around",
)

assert len(PARITY_INSTRUCTIONS) == 50, len(PARITY_INSTRUCTIONS)

#: Blank texts the graph must still handle (tokenised to just ``[CLS] [SEP]``) although
#: :meth:`TextEncoder.embed` refuses them.
BLANK_INSTRUCTIONS: tuple[str, ...] = (" ", "")
