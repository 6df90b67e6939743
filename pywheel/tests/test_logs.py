"""segdoom.logs on a real recording: Python decodes equal the Rust decodes
the recorder wrote beside each capture (the viewer channels: the RGB as the
actor's own PNG, decoded here by Pillow, the mask as a palette PNG whose
indices are the class ids),
the messages equal what the `mcap` package reads, and a truncated file reads
up to its last complete chunk."""

from __future__ import annotations

import io
import warnings

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from PIL import Image

import segdoom.codec as c
from segdoom.logs import CAPTURE_TYPE, CaptureFrame, LogFile, read_episodes


def _message_class(schema, cache):
    if schema.id not in cache:
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.AddSerializedFile(f.SerializeToString())
        cache[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return cache[schema.id]


def _reference(path):
    """(topic, type, log_time, data) of every message by the mcap package."""
    with open(path, "rb") as f:
        return [
            (ch.topic, s.name, m.log_time, m.data) for s, ch, m in make_reader(f).iter_messages(log_time_order=False)
        ]


def test_messages_equal_the_mcap_package(recording):
    ours = [tuple(m) for m in LogFile(recording).messages()]
    ref = _reference(recording)
    assert len(ours) == len(ref) > 0
    assert ours == ref


def test_python_decode_equals_rust_decode_on_recorded_frames(recording):
    cache = {}
    captures = {}
    compared_ss = compared_rgb = 0
    with open(recording, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            if schema.name == CAPTURE_TYPE:
                captures[channel.topic] = message.data
                continue
            if schema.name not in ("foxglove.RawImage", "foxglove.CompressedImage"):
                continue
            # The viewer images of a capture follow it on `<key>/rgb`, `<key>/ss`.
            key, kind = channel.topic.rsplit("/", 1)
            cap = CaptureFrame.from_bytes(captures[key])
            img = _message_class(schema, cache).FromString(message.data)
            if kind == "ss":
                rust = np.array(Image.open(io.BytesIO(img.data)))  # palette indices = class ids
                assert Image.open(io.BytesIO(img.data)).mode == "P"
                ours = c.decode_frame(cap.ss)
                assert cap.ss.codec == "segv1"
                np.testing.assert_array_equal(ours, rust)
                # And the bytes Rust wrote are the bytes our encoder makes.
                assert c.encode(ours, "segv1", cap.ss.num_classes) == cap.ss.data
                compared_ss += 1
            else:
                assert img.format == "png" and cap.rgb.codec == "png"
                assert img.data == cap.rgb.data, "the capture's own PNG"
                viewer = np.array(Image.open(io.BytesIO(img.data)).convert("RGB"))
                np.testing.assert_array_equal(c.decode_frame(cap.rgb), viewer)
                compared_rgb += 1
    assert compared_ss > 0 and compared_rgb > 0, (compared_ss, compared_rgb)


def test_episodes_as_arrays(recording):
    eps = read_episodes(recording)
    # Each of the 2 envs plays one whole episode; the next ones the
    # evaluation stopped come back marked incomplete.
    assert sum(e.complete for e in eps) >= 2, [(e.env_index, e.episode, len(e), e.complete) for e in eps]
    frames = list(LogFile(recording).capture_frames())
    assert sum(len(e) for e in eps) == len(frames)
    for e in eps:
        t = len(e)
        assert e.ss.shape[0] == t and e.ss.dtype == np.uint8 and e.ss.max() < 13
        assert e.rgb.shape == (t, *e.ss.shape[1:], 3)
        assert e.actions.shape == e.rewards.shape == (t,) and e.actions.max() < 18
        assert e.game_variables["health"].shape == (t,)
        assert e.game_variables["ammo"].shape[0] == t
        assert np.all(np.diff(e.steps.astype(np.int64)) == 1)
        mine = [f for f in frames if (f.actor_id, f.env_index, f.episode) == (e.actor_id, e.env_index, e.episode)]
        mine.sort(key=lambda f: f.step)
        np.testing.assert_array_equal(e.ss[-1], mine[-1].ss.decode())
        assert mine[0].episode_start
        assert mine[-1].episode_end == e.complete


def test_truncated_file_reads_up_to_its_last_complete_chunk(recording, tmp_path):
    full = recording.read_bytes()
    ref = [tuple(m) for m in LogFile(recording).messages()]
    cut = tmp_path / "cut.mcap"
    for keep in (len(full) // 2, len(full) - 20, 8 + 1):
        cut.write_bytes(full[:keep])
        log = LogFile(cut)
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            got = [tuple(m) for m in log.messages()]
        assert log.truncated, keep
        assert any("ends early" in str(x.message) for x in w)
        assert got == ref[: len(got)]
        # What it cut off still comes back as episodes.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            eps = list(LogFile(cut).episodes())
        assert sum(len(e) for e in eps) == sum(1 for m in got if m[1] == CAPTURE_TYPE)


def test_not_a_log_raises(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        LogFile(p)
    with pytest.raises(OSError):
        LogFile(tmp_path / "missing.mcap")
