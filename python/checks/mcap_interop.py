"""Reads a segdoom episode log with other people's code only: the `mcap`
package's reader and protobuf's runtime, decoding every message with the
FileDescriptorSet stored in the file's schema records (not segdoom's code).

usage: mcap_interop.py FILE.mcap
Prints one JSON object: message counts per schema name, the (topic, episode,
step, action) of every CaptureFrame, the frags of every EpisodeSummary, and
the width/height of the image channels (for PNGs, as their IHDR chunk gives
them, with the PNG colour type: 3 is indexed, 2 RGB).
"""

import json
import struct
import sys
from collections import Counter

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader


def message_class(schema, cache):
    if schema.id not in cache:
        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            try:
                pool.Add(f)
            except TypeError:
                pool.AddSerializedFile(f.SerializeToString())
        cache[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
    return cache[schema.id]


def main():
    counts = Counter()
    captures, summaries, images = [], [], {}
    cache = {}
    with open(sys.argv[1], "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            msg = message_class(schema, cache).FromString(message.data)
            counts[schema.name] += 1
            if schema.name == "segdoom.v1.CaptureFrame":
                captures.append([channel.topic, msg.episode, msg.step, msg.action, msg.episode_end])
            elif schema.name == "segdoom.v1.EpisodeSummary":
                summaries.append(msg.frags)
            elif schema.name == "foxglove.RawImage":
                images[channel.topic] = [msg.width, msg.height, msg.encoding, len(msg.data)]
            elif schema.name == "foxglove.CompressedImage":
                width, height, depth, colour = struct.unpack(">IIBB", msg.data[16:26])
                assert msg.data[:8] == b"\x89PNG\r\n\x1a\n" and msg.data[12:16] == b"IHDR"
                images[channel.topic] = [msg.format, len(msg.data), width, height, depth, colour]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    print(json.dumps({"counts": counts, "captures": captures, "summaries": summaries, "images": images,
                      "metadata": metadata}))


if __name__ == "__main__":
    main()
