"""Reads `segdoom replay dataset` exports as their users would and compares
them with the frames the Rust test decoded from the same recording.

Used by segdoom/tests/eplog.rs. The Pascal VOC directory is read with Pillow
(palette PNG masks, RGB PNGs, the ImageSets lists), the npz directory with
numpy.load; neither reader knows anything of segdoom.

usage: dataset_export.py VOC_DIR NPZ_DIR EXPECTED.json EXPECTED.bin
  EXPECTED.json: {"height", "width", "frames": [[actor, env, episode, step, rgb_crc32], ...]}
  EXPECTED.bin: those frames' masks (uint8 class ids), concatenated
Prints one JSON object: per format the frames found, how many masks and RGB
frames equal the expected ones, and the layout checks.
"""

import csv
import json
import os
import sys
import zlib

import numpy as np
from PIL import Image


def load_expected(meta_path, bin_path):
    meta = json.load(open(meta_path))
    h, w = meta["height"], meta["width"]
    masks = np.fromfile(bin_path, np.uint8).reshape(-1, h, w)
    where = {}
    for i, (actor, env, episode, step, crc) in enumerate(meta["frames"]):
        where[(actor, int(env), int(episode), int(step))] = (i, crc)
    return (h, w), masks, where


def classes_ok(classes):
    names = [c["name"] for c in classes["classes"]]
    return (
        classes["num_classes"] == 13
        and names[0] == "Floor/Ceiling"
        and names[1] == "Wall"
        and names[12] == "Self"
        and [c["id"] for c in classes["classes"]] == list(range(13))
    )


def check_voc(root, shape, masks, where):
    h, w = shape
    classes = json.load(open(os.path.join(root, "classes.json")))
    palette = [v for c in classes["classes"] for v in c["colour"]]
    rows = list(csv.DictReader(open(os.path.join(root, "frames.csv"))))
    sets = os.path.join(root, "ImageSets", "Segmentation")
    lists = {s: open(os.path.join(sets, f"{s}.txt")).read().split() for s in ("train", "val", "trainval")}
    r = {"frames": len(rows), "masks_equal": 0, "rgb_equal": 0, "modes": set(), "palette_ok": True,
         "unknown_frames": 0, "classes_ok": classes_ok(classes)}
    for row in rows:
        name = row["name"]
        key = (row["actor"], int(row["env"]), int(row["episode"]), int(row["step"]))
        if key not in where:
            r["unknown_frames"] += 1
            continue
        i, crc = where[key]
        with Image.open(os.path.join(root, "SegmentationClass", f"{name}.png")) as m:
            r["modes"].add(m.mode)
            r["palette_ok"] &= m.getpalette()[: len(palette)] == palette
            ids = np.asarray(m)
        r["masks_equal"] += int(ids.shape == (h, w) and np.array_equal(ids, masks[i]))
        with Image.open(os.path.join(root, "JPEGImages", f"{name}.png")) as im:
            r["modes"].add(im.mode)
            ok = im.mode == "RGB" and im.size == (w, h) and zlib.crc32(im.tobytes()) == crc
        r["rgb_equal"] += int(ok)
    names = [row["name"] for row in rows]
    r["sets_ok"] = (
        sorted(lists["train"] + lists["val"]) == sorted(names)
        and not set(lists["train"]) & set(lists["val"])
        and lists["trainval"] == lists["train"] + lists["val"]
        and all((row["name"] in lists["val"]) == (row["split"] == "val") for row in rows)
    )
    r["train"], r["val"] = len(lists["train"]), len(lists["val"])
    r["modes"] = sorted(r["modes"])
    return r


def check_npz(root, shape, masks, where):
    h, w = shape
    classes = json.load(open(os.path.join(root, "classes.json")))
    rows = list(csv.DictReader(open(os.path.join(root, "episodes.csv"))))
    r = {"files": len(rows), "frames": 0, "masks_equal": 0, "rgb_equal": 0, "unknown_frames": 0,
         "arrays_ok": True, "classes_ok": classes_ok(classes)}
    for row in rows:
        with np.load(os.path.join(root, row["file"])) as d:
            r["arrays_ok"] &= sorted(d.files) == ["action", "reward", "rgb", "ss", "step"]
            ss, rgb, step = d["ss"], d["rgb"], d["step"]
            n = int(row["frames"])
            r["arrays_ok"] &= (
                ss.dtype == np.uint8 and ss.shape == (n, h, w)
                and rgb.dtype == np.uint8 and rgb.shape == (n, h, w, 3)
                and step.shape == (n,) and d["action"].shape == (n,) and d["reward"].dtype == np.float32
            )
        for j in range(n):
            key = (row["actor"], int(row["env"]), int(row["episode"]), int(step[j]))
            if key not in where:
                r["unknown_frames"] += 1
                continue
            i, crc = where[key]
            r["frames"] += 1
            r["masks_equal"] += int(np.array_equal(ss[j], masks[i]))
            r["rgb_equal"] += int(zlib.crc32(np.ascontiguousarray(rgb[j]).tobytes()) == crc)
    return r


def main():
    voc, npz, meta, data = sys.argv[1:5]
    shape, masks, where = load_expected(meta, data)
    out = {"voc": check_voc(voc, shape, masks, where), "npz": check_npz(npz, shape, masks, where)}
    json.dump(out, sys.stdout, default=bool)


if __name__ == "__main__":
    main()
