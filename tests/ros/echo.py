"""A small `ros2 topic echo` for owas topics, with rclpy (Jazzy) and no ros2 CLI.

    python echo.py TOPIC [--type pkg/msg/Type] [--count N] [--frames N] [--timeout S]
                         [--jsonl FILE] [--quiet] [--qos reliable|best_effort]

The type is looked up in the ROS graph unless given. Each message is printed as ros2-style
YAML followed by `---` (as `ros2 topic echo` does). `--frames N` stops once N FrameAction
entries have arrived on an ActionSegmentation topic; `--jsonl` also writes one JSON object
per message (for tests). Exit status 0 when the requested count arrived, 2 on timeout.
"""

import argparse
import importlib
import json
import sys
import time

import rclpy

from finish import finish, supervise
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, DurabilityPolicy, HistoryPolicy


def msg_class(type_name):
    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def to_plain(msg):
    """Message -> nested dicts/lists in field order (what ros2 topic echo prints)."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {f: to_plain(getattr(msg, f)) for f in msg.get_fields_and_field_types()}
    if isinstance(msg, (list, tuple)) or type(msg).__name__ == "array":
        return [to_plain(x) for x in msg]
    if hasattr(msg, "tolist"):
        return msg.tolist()
    if isinstance(msg, bytes):
        return list(msg)
    return msg


def scalar(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        if v == "" or v.strip() != v or any(c in v for c in ":#{}[],&*!|>'\"%@`") or v.lower() in ("true", "false", "null", "yes", "no", "~"):
            return "'" + v.replace("'", "''") + "'"
        return v
    return str(v)


def yaml_lines(v, indent=0):
    """ros2 topic echo's layout: nested mappings indented by 2, sequence items as `- `."""
    pad = "  " * indent
    out = []
    if isinstance(v, dict):
        for k, x in v.items():
            if isinstance(x, dict):
                out.append(f"{pad}{k}:")
                out.extend(yaml_lines(x, indent + 1))
            elif isinstance(x, list):
                if not x:
                    out.append(f"{pad}{k}: []")
                elif all(not isinstance(e, (dict, list)) for e in x):
                    out.append(f"{pad}{k}:")
                    out.extend(f"{pad}- {scalar(e)}" for e in x)
                else:
                    out.append(f"{pad}{k}:")
                    for e in x:
                        sub = yaml_lines(e, indent + 1)
                        first = sub[0].lstrip() if sub else "{}"
                        out.append(f"{pad}- {first}")
                        out.extend(sub[1:])
            else:
                out.append(f"{pad}{k}: {scalar(x)}")
    else:
        out.append(f"{pad}{scalar(v)}")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("topic")
    ap.add_argument("--type", dest="type_name")
    ap.add_argument("--count", type=int, default=0, help="stop after N messages (0 = never)")
    ap.add_argument("--frames", type=int, default=0, help="stop after N frames (actions topics)")
    ap.add_argument("--timeout", type=float, default=0.0, help="give up after S seconds (0 = never)")
    ap.add_argument("--jsonl")
    ap.add_argument("--quiet", action="store_true", help="do not print YAML")
    ap.add_argument("--qos", choices=["reliable", "best_effort"], default="reliable")
    ap.add_argument("--depth", type=int, default=100)
    a = ap.parse_args()

    rclpy.init()
    node = Node("owas_echo")
    start = time.monotonic()
    expired = lambda: a.timeout > 0 and time.monotonic() - start > a.timeout

    type_name = a.type_name
    while type_name is None:
        for name, types in node.get_topic_names_and_types():
            if name == a.topic and types:
                type_name = types[0]
        if type_name is None:
            if expired():
                print(f"echo: topic {a.topic} not found", file=sys.stderr)
                finish(node, 2)
            rclpy.spin_once(node, timeout_sec=0.1)
    cls = msg_class(type_name)

    qos = QoSProfile(
        reliability=ReliabilityPolicy.RELIABLE if a.qos == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
        history=HistoryPolicy.KEEP_LAST,
        depth=a.depth,
    )
    state = {"messages": 0, "frames": 0}
    sink = open(a.jsonl, "w") if a.jsonl else None

    def on_msg(msg):
        plain = to_plain(msg)
        state["messages"] += 1
        state["frames"] += len(plain.get("frames", []))
        if not a.quiet:
            print("\n".join(yaml_lines(plain)))
            print("---", flush=True)
        if sink:
            sink.write(json.dumps(plain) + "\n")
            sink.flush()

    node.create_subscription(cls, a.topic, on_msg, qos)
    # Tell a waiting test that the subscription exists.
    print(f"echo: subscribed to {a.topic} [{type_name}]", file=sys.stderr, flush=True)

    def done():
        return (a.count and state["messages"] >= a.count) or (a.frames and state["frames"] >= a.frames)

    code = 0
    try:
        while rclpy.ok() and not done():
            if expired():
                code = 2
                print(f"echo: timeout after {state['messages']} messages, {state['frames']} frames", file=sys.stderr)
                break
            rclpy.spin_once(node, timeout_sec=0.05)
    except KeyboardInterrupt:
        pass
    if sink:
        sink.close()
    finish(node, code)


if __name__ == "__main__":
    supervise()
    sys.exit(main())
