#!/usr/bin/env python3
"""Opens owas rosbag2 directories with `rosbags` (an independent rosbag2 reader) and checks
them against their metadata.yaml: format version 9, MCAP storage, every topic's type, message
count and offered QoS, the type description hash of every topic against the RIHS01 hash that
rosbags computes from the message definitions stored in the bag, and every message decoded.

  check_rosbag2.py DIR [DIR ...]

Exits non-zero on any difference.
"""
import sys
from collections import Counter
from pathlib import Path

import yaml

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader


def check(path: Path) -> list[str]:
    problems = []
    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    if info["version"] != 9:
        problems.append(f"metadata version {info['version']}, not 9")
    if info["storage_identifier"] != "mcap":
        problems.append(f"storage {info['storage_identifier']}")
    with Reader(path) as r:
        declared = {c.topic: c for c in r.connections}
        total = r.message_count
        if total != sum(c.msgcount for c in r.connections):
            problems.append(f"message_count {total} != the topics' sum")
        for c in r.connections:
            q = c.ext.offered_qos_profiles
            if not q:
                problems.append(f"{c.topic}: no offered QoS profile")
    with AnyReader([path]) as a:
        counts = Counter()
        for conn, _t, raw in a.messages():
            a.deserialize(raw, conn.msgtype)
            counts[conn.topic] += 1
        for conn in a.connections:
            d = declared.get(conn.topic)
            if d is None:
                problems.append(f"{conn.topic}: in the file, not in metadata.yaml")
                continue
            if d.msgtype != conn.msgtype:
                problems.append(f"{conn.topic}: type {d.msgtype} in metadata, {conn.msgtype} in the file")
            want = a.typestore.hash_rihs01(conn.msgtype)
            if d.digest != want:
                problems.append(f"{conn.topic}: type_description_hash {d.digest}, rosbags computes {want}")
            if d.msgcount != counts[conn.topic]:
                problems.append(f"{conn.topic}: {d.msgcount} messages in metadata, {counts[conn.topic]} read")
    return problems


def main():
    bad = 0
    for arg in sys.argv[1:]:
        problems = check(Path(arg))
        for p in problems:
            print(f"{arg}: {p}")
        bad += bool(problems)
        if not problems:
            print(f"ok {arg}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
