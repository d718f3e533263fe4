"""Shared test helpers (scenes, ROS processes, CLI runs, small maps): imported by the test modules, which
never import each other."""
