"""A second ROS 2 node that looks at the bridge from outside: which topics, of which types, and
the messages it gets on each (tests/test_ros2.py).

``python -m tests.ros2_listener OUT.json SECONDS TOPIC...`` subscribes to every TOPIC it finds
in the graph (with the type the graph gives), and writes ``{"types": {topic: type}, "counts":
{topic: n}, "clock_s": [...]}`` to OUT.json when it has a message on each, or after SECONDS.
"""

import importlib
import json
import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy


def main():
    out, seconds, wanted = sys.argv[1], float(sys.argv[2]), set(sys.argv[3:])
    rclpy.init()
    node = Node("listener")
    types, counts, clock_s, subs = {}, {}, [], []
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)

    def on(topic):
        def cb(msg):
            counts[topic] = counts.get(topic, 0) + 1
            if topic == "/clock":
                clock_s.append(msg.clock.sec + msg.clock.nanosec * 1e-9)

        return cb

    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
        for name, kinds in node.get_topic_names_and_types():
            if name in wanted and name not in types:
                types[name] = kinds[0]
                pkg, _, cls = kinds[0].split("/")
                msg_cls = getattr(importlib.import_module(f"{pkg}.msg"), cls)
                subs.append(node.create_subscription(msg_cls, name, on(name), qos))
        if set(counts) >= wanted:
            break
    with open(out, "w", encoding="utf-8") as f:
        json.dump({"types": types, "counts": counts, "clock_s": clock_s}, f)
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
