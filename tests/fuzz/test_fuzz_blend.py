"""Fuzzing the .blend reading path (real bpy, Blender 4.2 and 5.0): a real rig file, truncated,
with a damaged block length, a damaged header or garbage appended, through ``cli.load_input``.

Not fuzzed here: random bit flips *inside* block contents. Blender's own reader trusts those and
crashes the process on some (5 of 40 files with 1-20 flipped bits and 1 of 40 with inserted bytes,
measured while writing this test, with wm.open_mainfile -- the operator File > Open runs), which no
Python code can catch.
"""
from __future__ import annotations

import random
import struct

import pytest

from motionrefit_addon.cli import CliError, load_input
from motionrefit_addon.demo import walk_clip

from .harness import clip_problem, run_cases

pytestmark = pytest.mark.blender

FAST, LONG = 60, 400


@pytest.fixture(scope="module")
def blend_seed(tmp_path_factory):
    from motionrefit_addon.blender import blend_io
    blend_io.build_rig_file(walk_clip(1.0, 30.0), "Walk")
    return blend_io.save_blend_atomic(tmp_path_factory.mktemp("fuzz-blend") / "rig.blend").read_bytes()


def _block_offsets(data: bytes) -> tuple[list[int], int, int]:
    """(offsets of the block headers, offset of the length field in a header, its size)."""
    if data[7:12] == b"17-01":
        pos, bhead, len_at, len_size, fmt = 17, 32, 16, 8, "<q"
    else:
        ptr = 8 if data[7:8] == b"-" else 4
        pos, bhead, len_at, len_size, fmt = 12, 16 + ptr, 4, 4, "<i"
    out = []
    while pos + bhead <= len(data):
        out.append(pos)
        if data[pos:pos + 4] == b"ENDB":
            break
        pos += bhead + struct.unpack(fmt, data[pos + len_at:pos + len_at + len_size])[0]
    return out, len_at, len_size


def _cases(data: bytes, count: int, seed: int):
    rng = random.Random(seed)
    blocks, len_at, len_size = _block_offsets(data)
    for n in range(count):
        b = bytearray(data)
        op = rng.choice(("truncate", "truncate", "block_length", "block_length", "header", "append"))
        if op == "truncate":
            b = b[:rng.randrange(len(b))]
        elif op == "block_length":
            at = rng.choice(blocks[:-1]) + len_at
            value = rng.choice([-1, -2 ** 31, 2 ** 31 - 1, len(data), len(data) * 2, 2 ** 40 if len_size == 8 else 2 ** 30])
            b[at:at + len_size] = value.to_bytes(len_size, "little", signed=True)
        elif op == "header":
            i = rng.randrange(7, 17)
            b[i] = rng.randrange(256)
        else:
            b += bytes(rng.randrange(256) for _ in range(rng.randint(1, 512)))
        yield f"case {n} (seed {seed}): {op}", bytes(b)


def _run(blend_seed, tmp_path, count, seed):
    from motionrefit_addon.blender.blend_io import BlendInputError
    path = tmp_path / "case.blend"

    def thunk_for(raw):
        def thunk():
            path.write_bytes(raw)
            return load_input(path).clip
        return thunk

    cases = ((label, thunk_for(raw)) for label, raw in _cases(blend_seed, count, seed))
    stats = run_cases("blend", cases, allowed=(BlendInputError, CliError), check=clip_problem, time_limit=20.0)
    print("\n" + stats.report())
    assert stats.cases == count and stats.failed == 0, stats.report()
    assert stats.refused > count // 3, stats.summary()


def test_fuzz_blend_fast(blend_seed, tmp_path):
    _run(blend_seed, tmp_path, FAST, 16)


@pytest.mark.fuzz_long
def test_fuzz_blend_long(blend_seed, tmp_path):
    import os
    import time
    _run(blend_seed, tmp_path, LONG, int(os.environ.get("MOTIONREFIT_FUZZ_SEED", time.strftime("%Y%m%d"))))
