"""``python -m services.ros2 [--front controller] --config FILE``: run the ROS 2 bridge.

Without ``--front`` it is the observer (service name ``ros2``); with ``--front controller`` it is
the run's controller, fronting a ROS 2 node (docs/ros2.md). Every other option is a service's
(``--help`` lists them).
"""

import argparse
import signal
import sys

# Block the stop signals before rclpy's, numpy's and Zenoh's threads start (they inherit the
# mask); service_main's signal thread takes SIGTERM/SIGINT.
signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})

FRONTS = ("controller",)


def main() -> int:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--front", choices=FRONTS, default=None)
    args, rest = pre.parse_known_args()
    if "-h" in rest or "--help" in rest:
        print(
            "--front controller: be the run's controller, taking the wrench of a ROS 2 node "
            "(docs/ros2.md); without it: the observer, publishing every stream\n"
        )
    try:
        from services.ros2.service import Ros2Controller, Ros2Observer
    except ImportError as exc:
        print(
            f"ros2: cannot import ROS 2 ({exc}); install the project's ros2 extra: "
            "pip install -e '.[ros2]'",
            file=sys.stderr,
        )
        return 2
    from shared.runtime import service_main

    cls = Ros2Controller if args.front == "controller" else Ros2Observer
    return service_main(cls, rest)


sys.exit(main())
