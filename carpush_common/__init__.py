"""carpush core: pure, typed algorithms for collaborative pushing with car-like robots.

Everything directly under this package is free of I/O and imports neither zenoh nor mujoco.
The subpackage ``carpush_common.sim`` is the one place that imports mujoco.
"""

__version__ = "0.1.0"
