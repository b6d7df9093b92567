"""Seeded .npz mutations: array-level (dtypes incl. complex, objects, strings; shapes; nan/inf/huge
values; keys dropped, renamed, added; ``mocap_frame_rate`` as a list, string, inf, 0; a header
declaring 10**10 frames) and byte-level (truncation, bit flips, zeroed blocks, in plain and
compressed archives, the zip directory, a lone .npy, a pickle)."""
from __future__ import annotations

import io
import pickle
import random
import warnings
import zipfile

import numpy as np

HOSTILE = [np.nan, np.inf, -np.inf, 1e308, -1e308, 1e300, 1e7, 5e-324, 0.0]


def _save(arrays: dict, rng: random.Random) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if rng.random() < 0.4 else np.savez)(buf, **arrays)
    return buf.getvalue()


def _header_bomb(arrays: dict, key: str) -> bytes:
    """An archive whose ``key`` member declares 10**10 frames (and holds a few bytes)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k, v in arrays.items():
            data = io.BytesIO()
            np.lib.format.write_array(data, np.asarray(v), allow_pickle=True)
            raw = data.getvalue()
            if k == key:
                a = np.asarray(v)
                header = {"descr": np.lib.format.dtype_to_descr(a.dtype), "fortran_order": False,
                          "shape": (10 ** 10,) + a.shape[1:]}
                h = io.BytesIO()
                np.lib.format.write_array_header_1_0(h, header)
                raw = h.getvalue() + raw[-64:]
            zf.writestr(f"{k}.npy", raw)
    return buf.getvalue()


def mutate_arrays(arrays: dict, rng: random.Random) -> tuple[str, dict | bytes]:
    a = {k: np.array(v) for k, v in arrays.items()}
    keys = sorted(a)
    op = rng.choice(("value", "value", "dtype", "shape", "drop", "rename", "rate", "rate", "up", "offsets",
                     "frames0", "bomb", "object", "extra"))
    if op == "value":
        k = rng.choice([k for k in ("poses", "trans", "motionrefit_offsets") if k in a])
        arr = np.real(a[k]).astype(np.float64) if a[k].dtype.kind in "fiuc" else np.zeros(a[k].shape)
        idx = tuple(rng.randrange(n) for n in arr.shape) if arr.size else ()
        if arr.size:
            arr[idx] = rng.choice(HOSTILE)
        a[k] = arr
    elif op == "dtype":
        k = rng.choice([k for k in ("poses", "trans") if k in a] or keys)
        kind = rng.choice(["complex", "f2", "f4", "i4", "u1", "bool", "str", "bytes", "cplx-real"])
        if kind == "complex":
            a[k] = a[k] + 1j * rng.choice([0.0, 1.0])
        elif kind == "cplx-real":
            a[k] = a[k].astype(np.complex128)
        elif kind == "str":
            a[k] = a[k].astype(str)
        elif kind == "bytes":
            a[k] = a[k].astype("S8")
        elif kind == "bool":
            a[k] = a[k] > 0
        else:
            with np.errstate(all="ignore"):
                a[k] = a[k].astype(kind)
        op += f":{k}:{kind}"
    elif op == "shape":
        k = rng.choice([k for k in ("poses", "trans") if k in a] or keys)
        sub = rng.choice(["T", "flat", "3d", "cut", "scalar", "one"])
        v = a[k]
        a[k] = {"T": v.T, "flat": v.ravel(), "3d": v[None], "cut": v[:, :-1] if v.shape[1] > 1 else v[:, :0],
                "scalar": np.float64(1.0), "one": v[:1]}[sub]
        op += f":{k}:{sub}"
    elif op == "drop":
        del a[rng.choice(keys)]
    elif op == "rename":
        k = rng.choice(keys)
        a[k.upper() if rng.random() < 0.5 else k + "_"] = a.pop(k)
    elif op == "rate":
        k = "mocap_frame_rate" if "mocap_frame_rate" in a else "mocap_framerate"
        a[k] = rng.choice([np.array([30.0, 60.0]), np.str_("30"), np.float64(np.inf), np.float64(np.nan), np.float64(0),
                           np.float64(-30), np.float64(1e-300), np.float64(1e300), np.complex128(30 + 1j),
                           np.array([], dtype=float), np.int64(30), np.float32(25), np.bool_(True)])
    elif op == "up":
        a["up_axis"] = rng.choice([np.str_("X"), np.str_(""), np.str_("y"), np.bytes_(b"Z"), np.float64(1.0),
                                   np.array(["Y", "Z"]), np.str_("Z" * 1000)])
    elif op == "offsets":
        a["motionrefit_offsets"] = rng.choice([np.zeros((22, 3)), np.zeros((55, 3)), np.full((55, 3), np.nan),
                                               np.full((55, 3), 1e9), np.zeros(165)])
    elif op == "frames0":
        a["poses"], a["trans"] = a["poses"][:0], a["trans"][:0]
    elif op == "bomb":
        return op, _header_bomb(a, rng.choice(["poses", "trans"]))
    elif op == "object":
        a[rng.choice(["poses", "trans", "mocap_frame_rate"])] = np.array([{"x": 1}, None], dtype=object)
    elif op == "extra":
        a["betas"] = np.full(16, np.nan)
        a["junk"] = np.zeros((3, 3))
    return op, a


def mutate_bytes(data: bytes, rng: random.Random) -> tuple[str, bytes]:
    b = bytearray(data)
    op = rng.choice(("truncate", "flip", "flip", "zero", "insert", "head", "tail_dir", "npy", "pickle", "empty"))
    if op == "truncate":
        b = b[: rng.randrange(len(b))]
    elif op == "flip":
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif op == "zero":
        i = rng.randrange(len(b))
        b[i:i + rng.randint(1, 256)] = bytes(min(len(b) - i, rng.randint(1, 256)))
    elif op == "insert":
        i = rng.randrange(len(b))
        b[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    elif op == "head":
        b[:4] = rng.choice([b"PK\x03\x03", b"\x00\x00\x00\x00", b"\x93NUM"])
    elif op == "tail_dir":
        i = max(0, len(b) - rng.randint(1, 120))
        b[i] ^= 0xFF
    elif op == "npy":
        buf = io.BytesIO()
        np.save(buf, np.zeros((10, 165)))
        b = bytearray(buf.getvalue())
    elif op == "pickle":
        b = bytearray(pickle.dumps({"poses": [1, 2, 3]}))
    elif op == "empty":
        b = bytearray()
    return op, bytes(b)


def cases(seeds: dict[str, dict], count: int, seed: int):
    """``count`` (label, file bytes) cases, reproducible from ``seed``."""
    rng = random.Random(seed)
    names = sorted(seeds)
    for n in range(count):
        name = rng.choice(names)
        arrays = seeds[name]
        ops = []
        data: dict | bytes = arrays
        for _ in range(rng.choice((1, 1, 2))):
            if isinstance(data, bytes):
                break
            try:
                op, data = mutate_arrays(data, rng)
            except (TypeError, ValueError, KeyError, IndexError):  # e.g. complex arithmetic on an array a former op made strings
                op = "skipped"
            ops.append(op)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw = data if isinstance(data, bytes) else _save(data, rng)
        if rng.random() < 0.35:
            op, raw = mutate_bytes(raw, rng)
            ops.append("bytes:" + op)
        yield f"case {n} (seed {seed}): {name} + {'+'.join(ops)}", raw
