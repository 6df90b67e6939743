"""The codec benchmark's anchors, timed on the same frames in the same process.

Imported by `segdoom codec bench` inside its embedded interpreter: the thesis'
numpy RLE (thesis appendix, "Vectorised RLE Implementation in NumPy") and the
compression methods of sb3-extra-buffers, the thesis author's buffer library.
Each function returns (total_bytes, encode_seconds, decode_seconds) for all
frames and checks that decoding gives the frames back.
"""

import time

import numpy as np


def thesis_rle(inarray):
    """The thesis' rle(): (run lengths, start positions, values)."""
    ia = np.asarray(inarray)
    n = len(ia)
    y = ia[1:] != ia[:-1]
    i = np.append(np.where(y), n - 1)
    z = np.diff(np.append(-1, i))
    p = np.cumsum(np.append(0, z))[:-1]
    return z, p, ia[i]


def index_dtype(pixels):
    """Smallest unsigned dtype holding the pixel count (as the thesis stored runs)."""
    for dt in (np.uint8, np.uint16, np.uint32):
        if pixels <= np.iinfo(dt).max:
            return dt
    return np.uint64


def bench_thesis_rle(frames, packed_values=False):
    flat = [f.ravel() for f in frames]
    idx = index_dtype(flat[0].size)
    t0 = time.perf_counter()
    enc = []
    for f in flat:
        z, p, v = thesis_rle(f)
        enc.append((v.astype(np.uint8), p.astype(idx), z.astype(idx)))
    t1 = time.perf_counter()
    out = np.empty_like(flat[0])
    ok = True
    for (v, p, z), f in zip(enc, flat):
        out[:] = np.repeat(v, z)
        ok = ok and np.array_equal(out, f)
    t2 = time.perf_counter()
    assert ok, "thesis rle round trip failed"
    itemsize = np.dtype(idx).itemsize
    total = sum(((len(v) + 1) // 2 if packed_values else len(v)) + 2 * itemsize * len(v) for v, _, _ in enc)
    return total, t1 - t0, t2 - t1


def _methods():
    # sb3-extra-buffers prints notes about optional extensions on import;
    # keep them off stdout, which carries --json.
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        from sb3_extra_buffers.compressed.compression_methods import COMPRESSION_METHOD_MAP
    return COMPRESSION_METHOD_MAP


def bench_sb3(frames, method):
    COMPRESSION_METHOD_MAP = _methods()

    m = COMPRESSION_METHOD_MAP[method]
    flat = [np.ascontiguousarray(f).ravel() for f in frames]
    n = flat[0].size
    runs_type = index_dtype(n)
    kw = dict(elem_type=np.uint8, runs_type=runs_type)
    t0 = time.perf_counter()
    enc = [m.compress(f, **kw) for f in flat]
    t1 = time.perf_counter()
    ok = True
    for e, f in zip(enc, flat):
        d = m.decompress(e, arr_configs=dict(shape=n, dtype=np.uint8), **kw)
        ok = ok and np.array_equal(np.asarray(d).ravel(), f)
    t2 = time.perf_counter()
    assert ok, f"sb3-extra-buffers {method} round trip failed"
    return sum(len(e) for e in enc), t1 - t0, t2 - t1


def available_sb3_methods():
    return [m for m in ("rle", "zstd", "lz4-block", "lz4-frame") if m in _methods()]
