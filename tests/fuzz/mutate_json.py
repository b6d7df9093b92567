"""Seeded JSON mutations for the job-file and manifest readers: a node of a real document is
replaced by a hostile value (wrong types, NaN/Infinity, huge numbers, deep nesting, long
strings), deleted, renamed or wrapped; sometimes the text itself is damaged (truncated, a
byte-order mark, invalid UTF-8, garbage)."""
from __future__ import annotations

import copy
import json
import random

HOSTILE = [None, True, False, 0, -1, -5, 1.5, 1e400, -1e400, float("nan"), 10 ** 30, "", "lots", "nan", "../../x",
           "/abs/path", "\x00", "\u202e", [], {}, [1, 2], {"a": 1}, "x" * 10_000, [[[[[]]]]], 42]
_MAX_DEPTH = 20   # the documents mutated are shallow; deeper nodes come from "deep" (text) only


def _nodes(doc, path=()):
    yield path
    if len(path) >= _MAX_DEPTH:
        return
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _nodes(v, path + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _nodes(v, path + (i,))


def _get(doc, path):
    for p in path:
        doc = doc[p]
    return doc


def mutate(doc, rng: random.Random) -> tuple[str, object]:
    doc = copy.deepcopy(doc)
    paths = list(_nodes(doc))
    path = rng.choice(paths)
    op = rng.choice(("replace", "replace", "replace", "delete", "rename", "wrap", "deep"))
    if not path:
        return "root-" + op, rng.choice(HOSTILE) if op == "replace" else [doc]
    parent, key = _get(doc, path[:-1]), path[-1]
    if op == "replace":
        parent[key] = copy.deepcopy(rng.choice(HOSTILE))
    elif op == "delete":
        del parent[key]
    elif op == "rename" and isinstance(parent, dict):
        parent[str(key).upper() + "_"] = parent.pop(key)
    elif op == "wrap":
        parent[key] = [parent[key]]
    elif op == "deep":  # written as text by to_bytes (a nested Python object would recurse here)
        parent[key] = f"__DEEP_{rng.choice((10, 900, 5000, 100_000))}__"
    return f"{op}:{'/'.join(map(str, path))}", doc


def to_bytes(doc, rng: random.Random) -> tuple[str, bytes]:
    text = json.dumps(doc)
    for depth in (10, 900, 5000, 100_000):
        text = text.replace(f'"__DEEP_{depth}__"', "[" * depth + "1" + "]" * depth)
    raw = text.encode("utf-8")
    r = rng.random()
    if r < 0.06:
        return "truncate", raw[: rng.randrange(len(raw) + 1)]
    if r < 0.09:
        return "bom", b"\xef\xbb\xbf" + raw
    if r < 0.12:
        i = rng.randrange(len(raw) + 1)
        return "bad-utf8", raw[:i] + b"\xff\xfe" + raw[i:]
    if r < 0.14:
        return "garbage", bytes(rng.randrange(256) for _ in range(64))
    return "", raw


def cases(doc, count: int, seed: int):
    rng = random.Random(seed)
    for n in range(count):
        d, ops = doc, []
        for _ in range(rng.choice((1, 1, 2, 3))):
            op, d = mutate(d, rng)
            ops.append(op)
        op, raw = to_bytes(d, rng)
        if op:
            ops.append(op)
        yield f"case {n} (seed {seed}): {'+'.join(ops)}", raw
