"""Run by tests/test_onboard_python.py with a car's Python (3.8, 3.10) in its onboard venv
(zenoh, msgpack, tomli only): the real :class:`services.mushr_adapter.MushrAdapter` over real zenoh
with a scripted car beside it (a fixed ``base_link`` pose, every drive command recorded), since
that Python has no ROS here. Prints READY, then on SIGINT one JSON line: the drive commands seen
and which heavy modules got imported.

``--world``: the world bridge instead (:class:`services.mushr_adapter.WorldBridge`) with the
scripted pose as the object's motion capture.

Usage: python tests/onboard_old_python.py ENDPOINT FLEET X,Y,THETA [--world]
"""

import importlib.metadata
import json
import logging
import math
import sys
import threading

import zenoh

from carpush_common.config import CarModel
from carpush_common.onboard.driver import DriveOutput, ObjectTracker, OnboardParams
from services import transport
from services.mushr_adapter import MushrAdapter, WorldBridge
from services.mushr_ros import Backend


class ScriptedCar(Backend):
    name = "scripted"

    def __init__(self, base_link):
        self.base_link = base_link
        self.drives = []
        self._stop = threading.Event()

    def start(self, on_pose, on_speed=None):
        x, y, th = self.base_link
        q = (0.0, 0.0, math.sin(th / 2), math.cos(th / 2))

        def loop():
            while not self._stop.wait(0.02):
                on_pose((x, y, 0.0), q)

        threading.Thread(target=loop, daemon=True).start()

    def drive(self, out: DriveOutput):
        self.drives.append((out.reason, out.speed, out.steer, out.safety))

    def close(self):
        self._stop.set()


def main():
    endpoint, fleet, pose = sys.argv[1], sys.argv[2], sys.argv[3]
    base_link = tuple(float(v) for v in pose.split(","))
    log = transport.setup_logging("old-python", False)
    stop = transport.StopFlag().install()
    car = ScriptedCar(base_link)
    cfg = transport.build_config("client", connect=[endpoint])
    if sys.argv[4:] == ["--world"]:
        with zenoh.open(cfg) as session:
            world = WorldBridge(session, fleet, 0.05, ObjectTracker(), car, log)
            try:
                world.run(stop)  # prints READY
            finally:
                world.close()
        heavy = sorted(m for m in ("numpy", "torch", "mujoco", "scipy") if m in sys.modules)
        print(json.dumps({"ticks": world.tick, "epoch": world.epoch, "heavy_modules": heavy}))
        return
    with zenoh.open(cfg) as session:
        adapter = MushrAdapter(session, fleet, 0, CarModel(), OnboardParams(), car, log)
        try:
            adapter.run(stop)  # prints READY
        finally:
            adapter.close()
    reasons = {}  # type: dict[str, int]
    for reason, _, _, _ in car.drives:
        reasons[reason] = reasons.get(reason, 0) + 1
    commanded = [d for d in car.drives if d[0] == "command"]
    heavy = sorted(m for m in ("numpy", "torch", "mujoco", "scipy") if m in sys.modules)
    print(
        json.dumps(
            {
                "python": list(sys.version_info[:3]),
                "zenoh": importlib.metadata.version("eclipse-zenoh"),
                "reasons": reasons,
                "last_command": commanded[-1] if commanded else None,
                "estop_on_safety": all(d[3] for d in car.drives if d[0] == "estop"),
                "states_sent": adapter.states_sent,
                "heavy_modules": heavy,
            }
        ),
        flush=True,
    )
    logging.shutdown()


if __name__ == "__main__":
    main()
