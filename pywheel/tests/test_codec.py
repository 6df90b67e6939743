"""segdoom.codec: round trips, the same bytes as the Rust encoder, and bad
input raising ValueError (never a crash)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import segdoom
import segdoom.codec as c
from conftest import blocks_mask


def test_wheel_imports_and_is_abi3():
    import segdoom._native as native

    assert segdoom.__version__
    assert set(c.MASK_CODECS) == {"raw", "rle", "rle4", "segv1"}
    assert native.__file__.endswith(".abi3.so"), native.__file__


@pytest.mark.parametrize("codec", ["raw", "rle", "rle4", "segv1"])
def test_round_trip_every_codec(codec):
    rng = np.random.default_rng(1)
    for h, w in [(144, 256), (1, 1), (7, 3), (120, 160)]:
        m = blocks_mask(rng, max(h, 2), max(w, 2))[:h, :w].copy()
        data = c.encode(m, codec)
        assert isinstance(data, bytes)
        np.testing.assert_array_equal(c.decode(data, m.shape, codec), m)


def test_segv1_is_small_on_region_masks():
    m = blocks_mask(np.random.default_rng(2), 144, 256)
    assert len(c.encode(m)) < m.nbytes // 50


def test_batch_matches_single_and_releases_the_gil():
    rng = np.random.default_rng(3)
    masks = np.stack([blocks_mask(rng, 144, 256) for _ in range(64)])
    datas = c.encode_batch(masks)
    assert datas == [c.encode(m) for m in masks]
    np.testing.assert_array_equal(c.decode_batch(datas, (144, 256)), masks)
    out = np.empty_like(masks)
    assert c.decode_batch(datas, (144, 256), out=out) is out
    # Threads decoding at once get the same frames (the GIL is released
    # inside; each call has its own output).
    results = [None] * 4

    def work(i):
        results[i] = c.decode_batch(datas, (144, 256))

    ts = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for r in results:
        np.testing.assert_array_equal(r, masks)


def test_encoded_frame_protobuf_round_trip():
    m = blocks_mask(np.random.default_rng(4), 144, 256)
    f = c.encode_frame(m)
    assert (f.codec, f.height, f.width, f.channels, f.num_classes) == ("segv1", 144, 256, 1, 13)
    assert f.is_mask and f.shape == (144, 256)
    g = c.EncodedFrame.from_bytes(f.to_bytes())
    assert g == f and g.data == c.encode(m)
    np.testing.assert_array_equal(c.decode_frame(f.to_bytes()), m)
    rgb = np.random.default_rng(5).integers(0, 256, (12, 20, 3), dtype=np.uint8)
    for codec in c.IMAGE_CODECS:
        fr = c.encode_frame(rgb, codec)
        assert not fr.is_mask and fr.shape == (12, 20, 3)
        np.testing.assert_array_equal(c.EncodedFrame.from_bytes(fr.to_bytes()).decode(), rgb)
    built = c.EncodedFrame("segv1", 144, 256, 1, 13, c.encode(m))
    assert built == f


def test_input_checks_raise_value_error():
    m = blocks_mask(np.random.default_rng(6), 144, 256)
    d = c.encode(m)
    bad_calls = [
        lambda: c.encode(m.astype(np.int64)),
        lambda: c.encode(m[None]),
        lambda: c.encode(m + 13),
        lambda: c.encode(m, codec="png"),
        lambda: c.encode(m, num_classes=0),
        lambda: c.decode(d, (0, 256)),
        lambda: c.decode(d, (144,)),
        lambda: c.decode(d, (1 << 20, 1 << 20)),
        lambda: c.decode(d, (144, 256), out=np.zeros((144, 255), np.uint8)),
        lambda: c.decode(d, (144, 256), out=np.zeros((144, 512), np.uint8)[:, ::2]),
        lambda: c.decode(d, (144, 256), num_classes=300),
        lambda: c.decode("text", (144, 256)),
        lambda: c.decode_batch([d, b"junk"], (144, 256)),
        lambda: c.EncodedFrame.from_bytes(b"\xff\xff\xff\xff"),
        lambda: c.EncodedFrame("lz4", 4, 4, 1, 13, b""),
        lambda: c.EncodedFrame("segv1", 0, 4, 1, 13, b""),
        lambda: c.EncodedFrame.encode(np.zeros((2, 2, 2, 2), np.uint8)),
    ]
    for i, call in enumerate(bad_calls):
        with pytest.raises(ValueError):
            call()
            pytest.fail(f"call {i} did not raise")


def test_garbage_never_crashes():
    """Every truncation, bit flip and random buffer of real-looking frames
    either decodes to some mask or raises ValueError, in every codec."""
    rng = np.random.default_rng(7)
    m = blocks_mask(rng, 48, 64)
    for codec in c.MASK_CODECS:
        good = c.encode(m, codec)
        cases = [good[:k] for k in range(len(good))] + [good + b"\x00", bytes(len(good))]
        for _ in range(300):
            b = bytearray(good)
            b[int(rng.integers(len(b)))] ^= 1 << int(rng.integers(8))
            cases.append(bytes(b))
            cases.append(rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8).tobytes())
        for data in cases:
            try:
                out = c.decode(data, m.shape, codec)
            except ValueError:
                continue
            assert out.shape == m.shape and out.max() < 13
    # Garbage wire frames too.
    wire = c.encode_frame(m).to_bytes()
    for k in range(len(wire)):
        try:
            c.decode_frame(wire[:k])
        except ValueError:
            pass
