"""Publishes a fixed simulated time on /clock (rosgraph_msgs/Clock), as `ros2 bag play --clock`
publishes the bag's time.

    python clock.py SECONDS_SINCE_EPOCH [--for S] [--rate HZ]
"""

import argparse
import time

import rclpy

from finish import finish, supervise
from rosgraph_msgs.msg import Clock


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sec", type=int)
    ap.add_argument("--for", dest="duration", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=20.0)
    a = ap.parse_args()
    rclpy.init()
    node = rclpy.create_node("owas_clock")
    pub = node.create_publisher(Clock, "/clock", 10)
    end = time.monotonic() + a.duration
    n = 0
    while time.monotonic() < end:
        m = Clock()
        m.clock.sec = a.sec
        m.clock.nanosec = n % 1_000_000_000
        pub.publish(m)
        n += 1
        time.sleep(1.0 / a.rate)
    finish(node, 0)


if __name__ == "__main__":
    supervise()
    main()
