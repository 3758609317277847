import lerobot_prefpi  # noqa: F401  (LeRobot plugin discovery imports this module)
