"""Seeded BVH mutations: each case is a real file (a written SMPL-X-tree walk, a cropped Bandai
take) with 1-3 mutations applied -- hostile numbers in offsets, channels, the frame time and the
frame count, structural damage (lines and tokens deleted, duplicated, swapped; braces and keywords
changed; truncation; garbage bytes), renamed or zeroed joints, and generated hierarchies (chains
hundreds to thousands of joints deep, very wide trees)."""
from __future__ import annotations

import random
import re

HOSTILE_NUMBERS = ["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e308", "-1e308", "1e309", "1e-320", "5e-324",
                   "0", "-0", "1e300", "-1e300", "1e6", "1000001", "-1e7", "3.4e38", "99999999999999999999",
                   "1e-300", "0x10", "1_000", "\u0661\u0662", "abc", "1e", ".", "-", "+1", "1,5", "2", "-1", "1e5"]
HOSTILE_COUNTS = ["0", "-1", "-5", "1", "2", "1000000", "10000000000", "1.5", "abc", "", "1e3", "99999999999999999999"]
CHANNEL_NAMES = ["Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation", "Wrotation", "xrotation"]
KEYWORDS = ["ROOT", "JOINT", "End Site", "OFFSET", "CHANNELS", "{", "}", "MOTION", "Frames:", "Frame Time:", "HIERARCHY"]
GARBAGE = ["\x00", "\ufeff", "\r", "\t", "\u2028", "\x85", "\udcff", "\U0001f600", "{{", "}}", "#", "//"]
_NUM = re.compile(r"-?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")


def _numeric_positions(lines, start=0, stop=None):
    """(line index, token index) of numeric tokens in lines[start:stop]."""
    out = []
    for i in range(start, len(lines) if stop is None else stop):
        for k, tok in enumerate(lines[i].split()):
            if _NUM.fullmatch(tok):
                out.append((i, k))
    return out


def _set_token(lines, i, k, value):
    toks = lines[i].split()
    indent = lines[i][: len(lines[i]) - len(lines[i].lstrip())]
    toks[k] = value
    lines[i] = indent + " ".join(toks)


def _motion_index(lines):
    for i, line in enumerate(lines):
        if line.strip() == "MOTION":
            return i
    return len(lines)


def _hostile_float(rng):
    if rng.random() < 0.6:
        return rng.choice(HOSTILE_NUMBERS)
    return f"{rng.choice([1, -1]) * rng.uniform(1, 10):.6g}e{rng.randint(-330, 330)}"


def mutate_once(lines: list[str], rng: random.Random) -> str:
    """Apply one mutation to ``lines`` in place; returns its name."""
    m = _motion_index(lines)
    op = rng.choice(("offset", "offset", "channel_value", "root_value", "frame_time", "frames", "channels", "number",
                     "del_line", "dup_line", "swap_lines", "del_token", "dup_token", "keyword", "garbage",
                     "truncate", "rename", "zero_offset", "blank_motion"))
    if op == "offset":
        pos = [(i, k) for i, k in _numeric_positions(lines, 0, m) if lines[i].split()[0] == "OFFSET"]
        if pos:
            i, k = rng.choice(pos)
            _set_token(lines, i, k, _hostile_float(rng))
    elif op in ("channel_value", "root_value"):
        first = m + 3
        if first < len(lines):
            i = rng.randrange(first, len(lines))
            toks = lines[i].split()
            if toks:
                k = rng.randrange(min(3, len(toks))) if op == "root_value" else rng.randrange(len(toks))
                _set_token(lines, i, k, _hostile_float(rng))
    elif op == "frame_time":
        for i in range(m, min(m + 4, len(lines))):
            if lines[i].startswith("Frame Time:"):
                lines[i] = "Frame Time: " + _hostile_float(rng)
    elif op == "frames":
        for i in range(m, min(m + 3, len(lines))):
            if lines[i].startswith("Frames:"):
                lines[i] = "Frames: " + rng.choice(HOSTILE_COUNTS)
    elif op == "channels":
        idx = [i for i in range(m) if lines[i].split()[:1] == ["CHANNELS"]]
        if idx:
            i = rng.choice(idx)
            toks = lines[i].split()
            sub = rng.randrange(4)
            if sub == 0:
                toks[1] = rng.choice(HOSTILE_COUNTS)
            elif sub == 1 and len(toks) > 2:
                toks[rng.randrange(2, len(toks))] = rng.choice(CHANNEL_NAMES)
            elif sub == 2 and len(toks) > 2:
                del toks[rng.randrange(2, len(toks))]
            else:
                toks.append(rng.choice(CHANNEL_NAMES))
            lines[i] = " ".join(toks)
    elif op == "number":
        pos = _numeric_positions(lines)
        if pos:
            i, k = rng.choice(pos)
            _set_token(lines, i, k, _hostile_float(rng))
    elif op == "del_line" and lines:
        del lines[rng.randrange(len(lines))]
    elif op == "dup_line" and lines:
        i = rng.randrange(len(lines))
        lines.insert(rng.randrange(len(lines) + 1), lines[i])
    elif op == "swap_lines" and len(lines) > 1:
        i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
    elif op in ("del_token", "dup_token") and lines:
        i = rng.randrange(len(lines))
        toks = lines[i].split()
        if toks:
            k = rng.randrange(len(toks))
            if op == "del_token":
                del toks[k]
            else:
                toks.insert(k, toks[k])
            lines[i] = " ".join(toks)
    elif op == "keyword" and lines:
        i = rng.randrange(min(len(lines), m + 3))
        toks = lines[i].split()
        if toks:
            toks[0] = rng.choice(KEYWORDS)
            lines[i] = " ".join(toks)
    elif op == "garbage" and lines:
        i = rng.randrange(len(lines))
        s = lines[i]
        k = rng.randrange(len(s) + 1)
        lines[i] = s[:k] + rng.choice(GARBAGE) + s[k:]
    elif op == "truncate":
        text = "\n".join(lines)
        cut = rng.randrange(len(text) + 1)
        lines[:] = text[:cut].split("\n")
    elif op == "rename":
        idx = [i for i in range(m) if lines[i].split()[:1] in (["ROOT"], ["JOINT"])]
        if idx:
            i = rng.choice(idx)
            head = lines[i].split()[0]
            other = lines[rng.choice(idx)].split()
            name = rng.choice([other[-1] if len(other) > 1 else "x", "pelvis", "Hips", "Neck", "", "a b", "Hips_"])
            lines[i] = lines[i][: len(lines[i]) - len(lines[i].lstrip())] + f"{head} {name}".rstrip()
    elif op == "zero_offset":
        idx = [i for i in range(m) if lines[i].split()[:1] == ["OFFSET"]]
        for i in rng.sample(idx, min(len(idx), rng.randint(1, 4))):
            lines[i] = lines[i][: len(lines[i]) - len(lines[i].lstrip())] + "OFFSET 0 0 0"
    elif op == "blank_motion":
        del lines[m + 3:]
    return op


def generated(rng: random.Random) -> tuple[str, str]:
    """A generated hierarchy: a deep chain, a wide tree or an empty/minimal file."""
    kind = rng.choice(("chain", "chain", "wide", "tiny"))
    if kind == "tiny":
        text = rng.choice(["", " ", "\n\n", "HIERARCHY", "HIERARCHY\nMOTION\nFrames: 1\nFrame Time: 0.033\n",
                           "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 1\nFrame Time: 0.033\n\n",
                           "\ufeffHIERARCHY\nROOT pelvis\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n}\n"
                           "MOTION\nFrames: 1\nFrame Time: 0.033\n0 0 0\n"])
        return "tiny", text
    depth = rng.choice([2, 50, 500, 996, 997, 999, 1000, 1001, 1500, 3000])
    root = rng.choice(["pelvis", "Hips", "root"])
    chans = rng.choice([0, 3])
    lines = ["HIERARCHY"]
    if kind == "chain":
        for d in range(depth):
            lines += [("ROOT " if d == 0 else "JOINT ") + (root if d == 0 else f"j{d}"), "{", f"OFFSET 0 {rng.choice([1, 0, 1e5])} 0"]
            lines.append("CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if d == 0
                         else ("CHANNELS 3 Zrotation Xrotation Yrotation" if chans else "CHANNELS 0"))
        lines += ["}"] * depth
        width = 6 + (depth - 1) * chans
    else:
        lines += [f"ROOT {root}", "{", "OFFSET 0 0 0", "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
        for d in range(depth):
            lines += [f"JOINT j{d}", "{", "OFFSET 1 0 0", "}"]
        lines.append("}")
        width = 6
    frames = rng.choice([1, 2, 5])
    lines += ["MOTION", f"Frames: {frames}", "Frame Time: 0.0333333"]
    lines += [" ".join(rng.choice(["0", "1", "45", "1e5"]) for _ in range(width))] * frames
    return f"{kind}{depth}", "\n".join(lines) + "\n"


def cases(seeds: dict[str, str], count: int, seed: int):
    """``count`` (label, text) cases from the seed texts, reproducible from ``seed``."""
    rng = random.Random(seed)
    names = sorted(seeds)
    for n in range(count):
        if rng.random() < 0.04:
            label, text = generated(rng)
            yield f"case {n} (seed {seed}): generated {label}", text
            continue
        name = rng.choice(names)
        lines = seeds[name].split("\n")
        ops = [mutate_once(lines, rng) for _ in range(rng.choice((1, 1, 1, 2, 3)))]
        yield f"case {n} (seed {seed}): {name} + {'+'.join(ops)}", "\n".join(lines)
