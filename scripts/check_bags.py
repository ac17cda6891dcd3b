#!/usr/bin/env python3
"""Independent reader/writer for owas bags: Python `mcap` + `mcap-ros2-support` (which decode
with the schema embedded in the bag) and rclpy's deserialize_message on the raw payloads.

  check_bags.py read BAG JSON   check a bag written by owas against its JSON dump
  check_bags.py write DIR       write bags with mcap-ros2-support (schemas from the installed
                                owas_msgs package) plus JSON dumps, for owas to check

Run with the venv of scripts/ros_venv.sh. Exits non-zero on any difference.
"""
import json
import math
import os
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer
from rclpy.serialization import deserialize_message

SEP = "=" * 80
INTS = {"octet", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64"}


def _msg_class(type_name):
    pkg, _, name = type_name.split("/")
    mod = __import__(f"{pkg}.msg", fromlist=[name])
    return getattr(mod, name)


class Checker:
    def __init__(self):
        self.problems = []

    def fail(self, where, what):
        self.problems.append(f"{where}: {what}")

    def value(self, where, ty, expected, actual):
        """Compares one field; `ty` is the rosidl field type (e.g. 'float', 'sequence<double>')."""
        if ty.startswith("sequence<") or ty.endswith("]"):
            inner = ty[len("sequence<"):-1] if ty.startswith("sequence<") else ty[: ty.index("[")]
            actual = list(actual)
            if len(expected) != len(actual):
                self.fail(where, f"length {len(expected)} != {len(actual)}")
                return
            for i, (e, a) in enumerate(zip(expected, actual)):
                self.value(f"{where}[{i}]", inner, e, a)
        elif ty == "float":
            # The bag holds a float32; the dump the shortest decimal that rounds to it.
            if np.float32(expected) != np.float32(actual) or float(np.float32(actual)) != float(actual):
                self.fail(where, f"float32 {expected!r} != {actual!r}")
        elif ty == "double":
            if not (float(expected) == float(actual) or (math.isnan(expected) and math.isnan(actual))):
                self.fail(where, f"float64 {expected!r} != {actual!r}")
        elif "/" in ty:
            name = ty.replace("/", "/msg/", 1) if ty.count("/") == 1 else ty
            self.message(where, _msg_class(name), expected, actual)
        elif ty == "boolean":
            if not isinstance(actual, bool) or expected is not actual:
                self.fail(where, f"boolean {expected!r} != {actual!r}")
        elif ty == "string" or ty in INTS:
            if type(expected) is not type(actual) or expected != actual:
                self.fail(where, f"{expected!r} != {actual!r} ({ty})")
        else:
            self.fail(where, f"field type {ty} is not handled by this checker")

    def message(self, where, cls, expected, actual):
        fields = cls.get_fields_and_field_types()
        if set(fields) != set(expected):
            self.fail(where, f"dump fields {sorted(expected)} != {cls.__name__} fields {sorted(fields)}")
            return
        for name, ty in fields.items():
            if not hasattr(actual, name):
                self.fail(where, f"decoded message has no field {name}")
                continue
            self.value(f"{where}.{name}", ty, expected[name], getattr(actual, name))


def read(bag, dump_path):
    with open(dump_path, encoding="utf-8") as f:
        dump = json.load(f)
    c = Checker()
    expected = dump["messages"]
    with open(bag, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        if header.profile != "ros2":
            c.fail("header", f"profile {header.profile!r}")
        md = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for name, want in dump["metadata"].items():
            if md.get(name) != want:
                c.fail(f"metadata {name}", f"{md.get(name)!r} != {want!r}")
        summary = reader.get_summary()
        for ch in summary.chunk_indexes:
            if ch.compression != "zstd":
                c.fail("chunk", f"compression {ch.compression!r}")
        n = 0
        for i, (schema, channel, message, decoded) in enumerate(
                reader.iter_decoded_messages(log_time_order=False)):
            n += 1
            where = f"message #{i} ({channel.topic})"
            if i >= len(expected):
                c.fail(where, "not in the dump")
                continue
            e = expected[i]
            if schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
                c.fail(where, f"encodings {schema.encoding}/{channel.message_encoding}")
            text = schema.data.decode()
            for line in text.splitlines():
                if line.startswith("="):
                    if line != SEP:
                        c.fail(where, f"separator line {line!r}")
            if channel.topic != e["topic"] or message.log_time != e["log_time_ns"]:
                c.fail(where, f"topic/time {channel.topic}/{message.log_time} != {e['topic']}/{e['log_time_ns']}")
            if schema.name != e["type"]:
                c.fail(where, f"schema {schema.name} != {e['type']}")
                continue
            cls = _msg_class(e["type"])
            # 1. mcap-ros2-support's dynamic decoder, driven by the schema text in the bag.
            c.message(where + " [mcap-ros2]", cls, e["msg"], decoded)
            # 2. rclpy's generated type support, driven by the installed owas_msgs package.
            c.message(where + " [rclpy]", cls, e["msg"], deserialize_message(message.data, cls))
        if n != len(expected):
            c.fail("messages", f"bag has {n}, dump has {len(expected)}")
    report(c, f"python read {bag} ({len(expected)} messages)")


def report(c, what):
    if c.problems:
        for p in c.problems[:50]:
            print("  " + p, file=sys.stderr)
        print(f"FAILED: {what}: {len(c.problems)} differences", file=sys.stderr)
        sys.exit(1)
    print(f"ok: {what}")


def schema_text(type_name, share):
    """rosbag2-style schema text, assembled from the installed .msg files."""
    def path(t):
        pkg, _, name = t.split("/")
        return os.path.join(share, pkg, "msg", name + ".msg")

    def deps(t, text):
        pkg = t.split("/")[0]
        out = []
        prims = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
                 "int32", "uint32", "int64", "uint64", "string", "wstring"}
        for line in text.splitlines():
            line = line.split("#")[0].strip()
            if not line:
                continue
            base = line.split()[0].split("[")[0].split("<")[0]
            if base in prims:
                continue
            full = base.replace("/", "/msg/") if "/" in base else f"{pkg}/msg/{base}"
            out.append(full)
        return out

    with open(path(type_name), encoding="utf-8") as f:
        root = f.read()
    parts, seen, todo = [root.rstrip("\n") + "\n"], {type_name}, deps(type_name, root)
    while todo:
        t = todo.pop(0)
        if t in seen:
            continue
        seen.add(t)
        with open(path(t), encoding="utf-8") as f:
            text = f.read()
        parts.append(f"{SEP}\nMSG: {t}\n{text.rstrip()}\n")
        todo.extend(deps(t, text))
    return "".join(parts)


def write(out):
    os.makedirs(out, exist_ok=True)
    share = os.path.join(sys.prefix, "share")

    def hdr(sec, ns, frame):
        return {"stamp": {"sec": sec, "nanosec": ns}, "frame_id": frame}

    def pt(x, y, z):
        return {"x": x, "y": y, "z": z}

    take = []
    for i in range(5):
        sec, ns = 200 + i, 123_000_000 * (i % 3)
        t = sec * 1_000_000_000 + ns
        take.append(("/owas/skeleton", t, "owas_msgs/msg/Skeleton", {
            "header": hdr(sec, ns, "world"),
            "joint_names": ["head", "neck"] if i == 1 else [],
            "positions": [pt(0.1 * i, -2.0 / 3.0, 1e-300), pt(-5e10, 0.0, 3.0)],
            "confidence": [0.1, 1.0 / 3.0],
        }))
        take.append(("/owas/objects", t + 5, "owas_msgs/msg/Objects", {
            "header": hdr(sec, ns + 5, "table"),
            "objects": [{"label": "bowl \u00e9", "instance_id": -i, "center": pt(0.2, 0.4, 0.6),
                         "corners": [pt(float(k), 0.5, -0.5) for k in range(8)] if i % 2 else [],
                         "confidence": 0.7}] * (i % 3),
        }))
        take.append(("/owas/labels", t + 5, "owas_msgs/msg/FrameLabel", {
            "stamp": {"sec": sec, "nanosec": ns}, "label_id": -1 if i == 4 else i,
            "label_name": "" if i == 4 else f"act{i}"}))
    take_md = {"name": "python_take", "layout": "h2o", "split": "train", "subject": "s1",
               "meta.writer": "mcap-ros2-support"}
    outputs = []
    for i in range(3):
        t = 9_000_000_000 + i
        outputs.append(("/owas/actions", t, "owas_msgs/msg/ActionSegmentation", {
            "header": hdr(9, i, "world"),
            "frames": [{"stamp": {"sec": 9, "nanosec": k}, "label_id": k, "label_name": f"c{k}",
                        "novel": k == 1, "novelty_score": 0.1 * k, "known_confidence": 1 - 0.1 * k,
                        "pseudo_class": 0 if k == 1 else -1} for k in range(i + 1)]}))
        outputs.append(("/owas/segments", t, "owas_msgs/msg/ActionSegment", {
            "header": hdr(9, i, "world"), "start": {"sec": 8, "nanosec": 0},
            "end": {"sec": 9, "nanosec": i}, "label_id": 2 ** 31 - 1, "label_name": "pour",
            "novel": True, "pseudo_class": i, "num_frames": 2 ** 32 - 1,
            "mean_novelty_score": 0.6}))
    for name, msgs, md in (("python_take", take, take_md), ("python_outputs", outputs, {"by": "python"})):
        with open(os.path.join(out, name + ".mcap"), "wb") as f:
            w = Writer(f, chunk_size=4096)
            w.add_metadata("owas", md)
            schemas = {}
            for topic, t, ty, msg in msgs:
                if ty not in schemas:
                    schemas[ty] = w.register_msgdef(ty, schema_text(ty, share))
                w.write_message(topic, schemas[ty], msg, log_time=t, publish_time=t)
            w.finish()
        dump = {"metadata": {"owas": md}, "messages": [
            {"topic": topic, "log_time_ns": t, "type": ty, "msg": msg} for topic, t, ty, msg in msgs]}
        with open(os.path.join(out, name + ".json"), "w", encoding="utf-8") as f:
            json.dump(dump, f, indent=1, ensure_ascii=False)
    print(f"wrote python_take.mcap and python_outputs.mcap to {out}")


def main():
    if len(sys.argv) == 4 and sys.argv[1] == "read":
        read(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 3 and sys.argv[1] == "write":
        write(sys.argv[2])
    else:
        print(__doc__, file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
