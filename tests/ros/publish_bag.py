"""Publishes the skeleton and objects messages of an owas MCAP bag with rclpy (Jazzy).

    python publish_bag.py BAG [--speed X] [--fps F] [--wait S] [--qos reliable|best_effort]
                          [--skeleton-form owas|tf|markers --joint-map MAP.yaml
                           --layout NAME --layout-joints A,B,... --scale S]
                          [--objects-form owas|poses --labels A,B,...]

Messages go out in log-time order. Each payload is decoded by rclpy's own deserializer into
the generated owas_msgs classes and published from there, so what the node receives is what
an rclpy publisher makes. Publishing starts once both topics have a matched subscriber
(volatile QoS loses what is sent before matching). Pacing: `--fps F` sends one skeleton every
1/F s (objects right after their skeleton); `--speed X` replays log time X times faster;
neither = as fast as the subscriber's acknowledgements allow.

Tracker forms, as body trackers and detectors publish them (positions times `--scale`, the
layout's unit to metres):
- `tf`: tf2_msgs/TFMessage, one transform per joint from the skeleton's frame to
  `<tracker joint>_<body>`, each frame in two messages, with a frame of the robot that is not
  a joint;
- `markers`: visualization_msgs/MarkerArray, marker id = body x 100 + tracker joint index;
- `named`: owas_msgs/Skeleton in the tracker's joint names (and the layout's unit);
- `poses`: geometry_msgs/PoseArray, pose i the object labelled `--labels[i]` (NaN if unseen).
The joint map names each layout joint's tracker joint; layout joints that map to several
tracker joints (an average) are not sent, their parts are. With `--second-body`, a second
person (body 2) three times farther from the sensor is sent as well.
"""

import argparse
import sys
import time

import rclpy

from finish import finish, supervise
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy, HistoryPolicy
from rclpy.serialization import deserialize_message
from mcap.reader import make_reader

from owas_msgs.msg import Skeleton, Objects
from geometry_msgs.msg import Pose, PoseArray, TransformStamped
from visualization_msgs.msg import Marker, MarkerArray

TOPICS = {"/owas/skeleton": Skeleton, "/owas/objects": Objects}


class Forms:
    """Turns owas messages into the tracker forms chosen on the command line."""

    def __init__(self, a):
        self.a = a
        self.joints = [j for j in a.layout_joints.split(",") if j]
        self.labels = [l for l in a.labels.split(",") if l]
        self.tracker = []
        self.single = {}  # layout joint -> tracker joint, for one-to-one entries
        if a.joint_map:
            import yaml
            with open(a.joint_map) as f:
                m = yaml.safe_load(f)
            self.tracker = list(m.get("joints", []))
            for target, src in m["layouts"][a.layout].items():
                if isinstance(src, str):
                    self.single[target] = src
                    if src not in self.tracker:
                        self.tracker.append(src)
        elif a.skeleton_form != "owas":
            self.single = {j: j for j in self.joints}
            self.tracker = list(self.joints)

    def skeleton_type(self):
        if self.a.skeleton_form == "named":
            return Skeleton
        if self.a.skeleton_form == "tf":
            from tf2_msgs.msg import TFMessage
            return TFMessage
        return MarkerArray if self.a.skeleton_form == "markers" else Skeleton

    def objects_type(self):
        return PoseArray if self.a.objects_form == "poses" else Objects

    def convert(self, topic, msg):
        if topic == "/owas/skeleton" and self.a.skeleton_form != "owas":
            return self.skeleton(msg)
        if topic == "/owas/objects" and self.a.objects_form == "poses":
            return [self.poses(msg)]
        return [msg]

    def bodies(self, msg):
        """[(body id, [(tracker joint, (x, y, z) in metres)])] of one skeleton message."""
        names = list(msg.joint_names) or self.joints
        s = self.a.scale
        joints = []
        for k, name in enumerate(names):
            conf = msg.confidence[k] if len(msg.confidence) else 1.0
            if conf <= 0 or name not in self.single:
                continue
            p = msg.positions[k]
            joints.append((self.single[name], (p.x * s, p.y * s, p.z * s)))
        out = [(1, joints)]
        if self.a.second_body:
            out.append((2, [(t, (x * 3, y * 3, z * 3)) for t, (x, y, z) in joints]))
        return out

    def skeleton(self, msg):
        if self.a.skeleton_form == "named":
            out = Skeleton(header=msg.header)
            for t, (x, y, z) in self.bodies(msg)[0][1]:
                out.joint_names.append(t)
                p = type(msg.positions[0])()
                p.x, p.y, p.z = x, y, z
                out.positions.append(p)
                out.confidence.append(1.0)
            return [out]
        if self.a.skeleton_form == "markers":
            arr = MarkerArray()
            for body, joints in self.bodies(msg):
                for t, (x, y, z) in joints:
                    mk = Marker()
                    mk.header = msg.header
                    mk.ns = "body_tracking"
                    mk.id = body * 100 + self.tracker.index(t)
                    mk.type = Marker.SPHERE
                    mk.action = Marker.ADD
                    mk.pose.position.x, mk.pose.position.y, mk.pose.position.z = x, y, z
                    mk.pose.orientation.w = 1.0
                    arr.markers.append(mk)
            return [arr]
        from tf2_msgs.msg import TFMessage
        transforms = []
        for body, joints in self.bodies(msg):
            for t, (x, y, z) in joints:
                tr = TransformStamped()
                tr.header = msg.header
                tr.child_frame_id = f"{t}_{body}"
                tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z = x, y, z
                tr.transform.rotation.w = 1.0
                transforms.append(tr)
        robot = TransformStamped()
        robot.header.stamp = msg.header.stamp
        robot.header.frame_id = "base_link"
        robot.child_frame_id = msg.header.frame_id
        robot.transform.rotation.w = 1.0
        half = len(transforms) // 2
        return [TFMessage(transforms=[robot] + transforms[:half]), TFMessage(transforms=transforms[half:])]

    def poses(self, msg):
        s = self.a.scale
        out = PoseArray(header=msg.header)
        for label in self.labels:
            seen = [o for o in msg.objects if o.label == label and o.confidence > 0]
            p = Pose()
            p.orientation.w = 1.0
            if seen:
                c = max(seen, key=lambda o: o.confidence).center
                p.position.x, p.position.y, p.position.z = c.x * s, c.y * s, c.z * s
            else:
                p.position.x = p.position.y = p.position.z = float("nan")
            out.poses.append(p)
        return out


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
    ap.add_argument("--skeleton-form", choices=["owas", "named", "tf", "markers"], default="owas")
    ap.add_argument("--objects-form", choices=["owas", "poses"], default="owas")
    ap.add_argument("--joint-map", help="owas joint map YAML (tracker names)")
    ap.add_argument("--layout", default="bimacs")
    ap.add_argument("--layout-joints", default="", help="the layout's joint names, in order")
    ap.add_argument("--labels", default="", help="poses: the object class of each pose")
    ap.add_argument("--scale", type=float, default=1.0, help="layout unit to metres")
    ap.add_argument("--second-body", action="store_true")
    a = ap.parse_args()
    form = Forms(a)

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
    types = {"/owas/skeleton": form.skeleton_type(), "/owas/objects": form.objects_type()}
    pubs = {t: node.create_publisher(types[t], names[t], qos) for t in TOPICS}
    end = time.monotonic() + a.wait
    while any(p.get_subscription_count() == 0 for p in pubs.values()):
        if time.monotonic() > end:
            print("publish_bag: no subscriber matched", file=sys.stderr)
            finish(node, 2)
        rclpy.spin_once(node, timeout_sec=0.05)
    for t in a.wait_topic:
        while node.count_publishers(t) == 0 or node.count_subscribers(t) == 0:
            if time.monotonic() > end:
                print(f"publish_bag: {t} has no publisher or subscriber", file=sys.stderr)
                finish(node, 2)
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
        for out in form.convert(topic, deserialize_message(data, TOPICS[topic])):
            pubs[topic].publish(out)
        sent[topic] += 1
    # Give the reliable writers time to be acknowledged before the node goes away.
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    print(f"publish_bag: sent {sent['/owas/skeleton']} skeleton and {sent['/owas/objects']} objects messages",
          file=sys.stderr)
    finish(node, 0)


if __name__ == "__main__":
    supervise()
    sys.exit(main())
