"""``python -m amb_bringup.group NAME... --ros-args ...``: several nodes of the graph in one
process on one control loop (`amb run --control-path-process` starts the sensors, controller
and actuators so), with the parameters and remappings of the ``--ros-args`` for all of them.
"""

from __future__ import annotations

import sys

from amb_bringup.run import NODE_MODULES, node_class
from amb_ros.common import run_nodes


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    rest = argv[1:]
    names = rest[:rest.index("--ros-args")] if "--ros-args" in rest else rest
    unknown = [n for n in names if n not in NODE_MODULES or n == "plant_sim"]
    if not names or unknown or len(set(names)) != len(names):
        print(f"usage: python -m {__spec__.name if __spec__ else 'amb_bringup.group'} NAME... "
              f"[--ros-args ...], each NAME once, of {', '.join(list(NODE_MODULES)[1:])}",
              file=sys.stderr)
        return 2
    return run_nodes([node_class(name) for name in names], argv)


if __name__ == "__main__":
    raise SystemExit(main())
