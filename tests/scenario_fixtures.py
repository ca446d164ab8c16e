"""Scenarios shared by the planning and control tests."""

# a short lateral move past a wall: ~60 steps of motion
SMALL = {
    "name": "small",
    "object": "cyl35",
    "goal": {"position": [36.5, 103.5], "tolerance": 2.0},
    "workspace": {"x": [-40, 100], "y": [70, 112]},
    "obstacles": [{"name": "wall", "rect": [58, 60, 90, 96]},
                  {"name": "roof", "polygon": [[0, 124], [60, 124], [60, 140], [0, 140]]}],
    "planner": {"time": 20, "steps": [3, 15]},
}
