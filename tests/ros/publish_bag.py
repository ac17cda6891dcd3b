"""Publishes the skeleton and objects messages of an owas MCAP bag with rclpy (Jazzy).

    python publish_bag.py BAG [--speed X] [--fps F] [--wait S] [--qos reliable|best_effort]

Messages go out in log-time order. Each payload is decoded by rclpy's own deserializer into
the generated owas_msgs classes and published from there, so what the node receives is what
an rclpy publisher makes. Publishing starts once both topics have a matched subscriber
(volatile QoS loses what is sent before matching). Pacing: `--fps F` sends one skeleton every
1/F s (objects right after their skeleton); `--speed X` replays log time X times faster;
neither = as fast as the subscriber's acknowledgements allow.
"""

import argparse
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy, HistoryPolicy
from rclpy.serialization import deserialize_message
from mcap.reader import make_reader

from owas_msgs.msg import Skeleton, Objects

TOPICS = {"/owas/skeleton": Skeleton, "/owas/objects": Objects}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bag")
    ap.add_argument("--speed", type=float, default=0.0)
    ap.add_argument("--fps", type=float, default=0.0)
    ap.add_argument("--wait", type=float, default=20.0, help="longest wait for subscribers, s")
    ap.add_argument("--qos", choices=["reliable", "best_effort"], default="reliable")
    ap.add_argument("--skeleton-topic", default="/owas/skeleton")
    ap.add_argument("--objects-topic", default="/owas/objects")
    ap.add_argument("--wait-topic", action="append", default=[],
                    help="also wait until this topic has a publisher and a subscriber (repeatable)")
    a = ap.parse_args()

    msgs = []
    with open(a.bag, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(topics=list(TOPICS)):
            msgs.append((message.log_time, channel.topic, message.data))
    msgs.sort(key=lambda m: m[0])  # stable: ties keep file order
    if not msgs:
        print(f"publish_bag: no skeleton or objects messages in {a.bag}", file=sys.stderr)
        return 1

    rclpy.init()
    node = Node("owas_bag_publisher")
    qos = QoSProfile(
        reliability=ReliabilityPolicy.RELIABLE if a.qos == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_LAST,
        depth=100,
    )
    names = {"/owas/skeleton": a.skeleton_topic, "/owas/objects": a.objects_topic}
    pubs = {t: node.create_publisher(cls, names[t], qos) for t, cls in TOPICS.items()}
    end = time.monotonic() + a.wait
    while any(p.get_subscription_count() == 0 for p in pubs.values()):
        if time.monotonic() > end:
            print("publish_bag: no subscriber matched", file=sys.stderr)
            return 2
        rclpy.spin_once(node, timeout_sec=0.05)
    for t in a.wait_topic:
        while node.count_publishers(t) == 0 or node.count_subscribers(t) == 0:
            if time.monotonic() > end:
                print(f"publish_bag: {t} has no publisher or subscriber", file=sys.stderr)
                return 2
            rclpy.spin_once(node, timeout_sec=0.05)
    if a.wait_topic:
        # The graph shows both ends; give their endpoints a moment to match each other.
        time.sleep(1.0)

    t0_log = msgs[0][0]
    t0 = time.monotonic()
    sent = {t: 0 for t in TOPICS}
    frames = 0
    for log_time, topic, data in msgs:
        if a.fps > 0 and topic == "/owas/skeleton":
            due = t0 + frames / a.fps
            frames += 1
        elif a.speed > 0:
            due = t0 + (log_time - t0_log) * 1e-9 / a.speed
        else:
            due = 0
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pubs[topic].publish(deserialize_message(data, TOPICS[topic]))
        sent[topic] += 1
    # Give the reliable writers time to be acknowledged before the node goes away.
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(f"publish_bag: sent {sent['/owas/skeleton']} skeleton and {sent['/owas/objects']} objects messages",
          file=sys.stderr)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
