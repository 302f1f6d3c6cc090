"""rc-hil services: trajectory, position controller, disturbance, monitor, launcher."""

__version__ = "0.1.0"
