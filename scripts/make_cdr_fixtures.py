#!/usr/bin/env python3
"""Writes the CDR fixtures of tests/fixtures/cdr/ with rclpy's serialize_message (Fast CDR),
the reference encoder the Rust CDR code must match byte for byte.

For each case NAME it writes:
  NAME.json     the message values (field names as in the .msg files)
  NAME.raw.bin  the bytes exactly as rclpy produced them
  NAME.bin      the same bytes with alignment padding set to zero

Fast CDR leaves alignment padding uninitialised (whatever was in the buffer), so the raw bytes
are not reproducible; the padding positions are found here by walking the type definitions
independently of any CDR library, and zeroed. The zeroed bytes are checked to deserialize to the
same message. Run with the venv of scripts/ros_venv.sh:

  /work/venvs/ros/bin/python scripts/make_cdr_fixtures.py [OUT_DIR]
"""
import json
import os
import sys

from rclpy.serialization import deserialize_message, serialize_message
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from std_msgs.msg import Header
from owas_msgs.msg import (ActionSegment, ActionSegmentation, FrameAction, FrameLabel, Object,
                           Objects, Skeleton)

PRIM_SIZE = {"boolean": 1, "octet": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
             "int32": 4, "uint32": 4, "int64": 8, "uint64": 8, "float": 4, "double": 8}


class Walker:
    """Computes the byte positions of alignment padding in a plain-CDR body."""

    def __init__(self):
        self.pos = 0
        self.pads = []

    def align(self, n):
        pad = (-self.pos) % n
        self.pads.extend(range(self.pos, self.pos + pad))
        self.pos += pad

    def value(self, ty, v):
        if ty.startswith("sequence<"):
            inner = ty[len("sequence<"):-1]
            self.align(4)
            self.pos += 4
            for item in v:
                self.value(inner, item)
        elif ty == "string":
            self.align(4)
            self.pos += 4 + len(v.encode("utf-8")) + 1
        elif ty in PRIM_SIZE:
            self.align(PRIM_SIZE[ty])
            self.pos += PRIM_SIZE[ty]
        else:
            self.message(v)

    def message(self, m):
        for name, ty in m.get_fields_and_field_types().items():
            self.value(ty, getattr(m, name))


def to_plain(v):
    if hasattr(v, "get_fields_and_field_types"):
        return {n: to_plain(getattr(v, n)) for n in v.get_fields_and_field_types()}
    if isinstance(v, (list, tuple)) or type(v).__name__ == "array" or hasattr(v, "tolist"):
        return [to_plain(x) for x in (v.tolist() if hasattr(v, "tolist") else v)]
    return v


def t(sec, nanosec):
    return Time(sec=sec, nanosec=nanosec)


def hdr(sec, nanosec, frame):
    return Header(stamp=t(sec, nanosec), frame_id=frame)


def pt(x, y, z):
    return Point(x=x, y=y, z=z)


def cases():
    # Float values are dyadic so that f32 and JSON round trips are exact.
    yield "time", t(-2, 300000000)
    yield "header", hdr(1700000000, 999999999, "camera_rgb_optical_frame")
    yield "point", pt(1.5, -2.25, 12345.6875)
    yield "skeleton_empty", Skeleton()
    yield "skeleton", Skeleton(
        header=hdr(12, 500000000, "world"),
        joint_names=["wrist", "thumb_tip", ""],
        positions=[pt(0.125, 0.25, 0.5), pt(-1.0, 2.0, -3.5), pt(0.0, 0.0, 0.0)],
        confidence=[1.0, 0.5, 0.0])
    yield "skeleton_no_names", Skeleton(
        header=hdr(0, 1, "w"), joint_names=[], positions=[pt(1.0, 2.0, 3.0)], confidence=[0.75])
    yield "object", Object(label="knife", instance_id=-7, center=pt(0.5, 0.5, 1.25), corners=[],
                           confidence=0.875)
    corners = [pt(float((k >> 2) & 1), float((k >> 1) & 1), float(k & 1)) for k in range(8)]
    yield "objects", Objects(header=hdr(3, 250000000, "table"), objects=[
        Object(label="milk", instance_id=1, center=pt(0.5, 0.5, 0.5), corners=corners,
               confidence=0.5),
        Object(label="caf\u00e9 \u2615", instance_id=2147483647, center=pt(-0.0625, 8.0, 1e3),
               corners=[], confidence=1.0)])
    yield "objects_empty", Objects()
    fa = FrameAction(stamp=t(5, 5), label_id=9, label_name="novel-1", novel=True,
                     novelty_score=0.8125, known_confidence=0.1875, pseudo_class=1)
    yield "frame_action", fa
    yield "action_segmentation", ActionSegmentation(header=hdr(6, 0, "world"), frames=[
        fa, FrameAction(stamp=t(6, 0), label_id=2, label_name="cut", novel=False,
                        novelty_score=0.25, known_confidence=0.75, pseudo_class=-1)])
    yield "frame_label", FrameLabel(stamp=t(7, 123456789), label_id=-1, label_name="")
    yield "frame_label_named", FrameLabel(stamp=t(7, 1), label_id=3, label_name="ab")
    yield "action_segment", ActionSegment(
        header=hdr(8, 8, "world"), start=t(1, 0), end=t(2, 500000000), label_id=-2147483648,
        label_name="pour", novel=True, pseudo_class=0, num_frames=4294967295,
        mean_novelty_score=0.5)


def main():
    out = sys.argv[1] if len(sys.argv) > 1 else os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "cdr")
    os.makedirs(out, exist_ok=True)
    index = {}
    for name, msg in cases():
        raw = serialize_message(msg)
        assert raw[:4] == b"\x00\x01\x00\x00", raw[:4]
        w = Walker()
        w.message(msg)
        assert w.pos == len(raw) - 4, (name, w.pos, len(raw) - 4)
        clean = bytearray(raw)
        for p in w.pads:
            clean[4 + p] = 0
        back = deserialize_message(bytes(clean), type(msg))
        assert back == msg, name
        with open(os.path.join(out, name + ".raw.bin"), "wb") as f:
            f.write(raw)
        with open(os.path.join(out, name + ".bin"), "wb") as f:
            f.write(bytes(clean))
        with open(os.path.join(out, name + ".json"), "w") as f:
            json.dump(to_plain(msg), f, indent=1, ensure_ascii=False)
            f.write("\n")
        index[name] = f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"
    with open(os.path.join(out, "index.json"), "w") as f:
        json.dump(index, f, indent=1, sort_keys=True)
        f.write("\n")
    print(f"wrote {len(index)} CDR fixtures to {out}")


if __name__ == "__main__":
    main()
