#!/usr/bin/env python3
"""Reads an owas bag with `rosbags` (AnyReader, decoding with the schemas stored in the bag)
and compares it with its JSON dump (see examples/bag_interop.rs): topics, types, log times,
message count and every field of every message (rosbags does not read MCAP metadata).

  check_rosbags.py BAG JSON

Exits non-zero on any difference.
"""
import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore


def plain(v):
    """A rosbags value as plain Python (dicts, lists, scalars)."""
    if dataclasses.is_dataclass(v):
        return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)
                if f.name != "__msgtype__"}
    if isinstance(v, np.ndarray):
        return [plain(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def same(where, e, a, problems):
    if isinstance(e, dict):
        if not isinstance(a, dict) or set(e) != set(a):
            problems.append(f"{where}: fields {sorted(e)} != {sorted(a) if isinstance(a, dict) else a!r}")
            return
        for k in e:
            same(f"{where}.{k}", e[k], a[k], problems)
    elif isinstance(e, list):
        if not isinstance(a, list) or len(e) != len(a):
            problems.append(f"{where}: {e!r} != {a!r}")
            return
        for i, (x, y) in enumerate(zip(e, a)):
            same(f"{where}[{i}]", x, y, problems)
    elif isinstance(e, bool) or isinstance(a, bool):
        if e is not a:
            problems.append(f"{where}: {e!r} != {a!r}")
    elif isinstance(e, float) or isinstance(a, float):
        # float64 fields match exactly; float32 ones are dumped as the shortest decimal that
        # rounds to the stored value.
        ok = float(e) == float(a) or (math.isnan(e) and math.isnan(a)) or (
            float(np.float32(a)) == float(a) and np.float32(e) == np.float32(a))
        if not ok:
            problems.append(f"{where}: {e!r} != {a!r}")
    elif e != a or type(e) is not type(a):
        problems.append(f"{where}: {e!r} != {a!r}")


def main():
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    bag, dump_path = Path(sys.argv[1]), sys.argv[2]
    with open(dump_path, encoding="utf-8") as f:
        expected = json.load(f)["messages"]
    problems = []
    n = 0
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for i, (conn, t, raw) in enumerate(reader.messages()):
            n += 1
            where = f"message #{i} ({conn.topic})"
            if i >= len(expected):
                problems.append(f"{where}: not in the dump")
                continue
            e = expected[i]
            if (conn.topic, t, conn.msgtype) != (e["topic"], e["log_time_ns"], e["type"]):
                problems.append(f"{where}: {conn.topic}/{t}/{conn.msgtype} != "
                                f"{e['topic']}/{e['log_time_ns']}/{e['type']}")
                continue
            same(where, e["msg"], plain(reader.deserialize(raw, conn.msgtype)), problems)
    if n != len(expected):
        problems.append(f"rosbags read {n} messages, the dump has {len(expected)}")
    if problems:
        for p in problems[:50]:
            print(f"  {p}", file=sys.stderr)
        print(f"FAIL rosbags read {bag}: {len(problems)} differences", file=sys.stderr)
        sys.exit(1)
    print(f"ok: rosbags read {bag} ({n} messages) as dumped in {dump_path}")


if __name__ == "__main__":
    main()
