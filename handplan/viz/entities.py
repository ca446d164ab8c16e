"""The entity paths and timelines of every handplan recording, in one place (see `handplan.viz`).

Tests and the blueprint refer to these names; renaming one changes the
documented tree, so keep `handplan/viz/__init__.py` in step.
"""

from __future__ import annotations

APPLICATION_ID = "handplan"

# ---- timelines
STEP = "step"            # control step (10 Hz), sequence; global over episodes in data recordings
WALL_TIME = "wall_time"  # wall clock (timestamp) of live loops (`log_step`)
EPISODE = "episode"      # episode / validation-path index, sequence, in data recordings

# ---- the 2D hand frame (mm): the Spatial2D view's origin
SPACE = "hand_frame"
PALM = f"{SPACE}/hand/palm"
FINGERS = f"{SPACE}/hand/fingers"
MARKERS = f"{SPACE}/hand/markers"
OUTLINE = f"{SPACE}/object/outline"
HEADING = f"{SPACE}/object/heading"
CENTRE = f"{SPACE}/object/centre"
OBSTACLES = f"{SPACE}/scene/obstacles"
GOAL = f"{SPACE}/scene/goal"
WORKSPACE = f"{SPACE}/scene/workspace"
PLAN_PATH = f"{SPACE}/plan/path"
PLAN_TREE = f"{SPACE}/plan/tree"
PLAN_TREE_INVALID = f"{SPACE}/plan/tree_invalid"
TRACKED = f"{SPACE}/tracked/path"
REFERENCE = f"{SPACE}/control/reference"
PREDICTED = f"{SPACE}/model/predicted"
PREDICTED_PATH = f"{SPACE}/model/predicted_path"
UNCERTAINTY = f"{SPACE}/model/uncertainty"
ROLLOUTS = f"{SPACE}/model/rollouts"
DATA_PATHS = f"{SPACE}/data/paths"
COVERAGE = f"{SPACE}/data/coverage"

# ---- time series
LOAD = ("loads/load1", "loads/load2")
LOAD_PREDICTED = ("loads/load1_predicted", "loads/load2_predicted")
POSITION = ("position/x", "position/y")
POSITION_PREDICTED = ("position/x_predicted", "position/y_predicted")
POSITION_REFERENCE = ("position/x_reference", "position/y_reference")
COMMAND = ("actuators/command1", "actuators/command2")
ACTUATOR_ANGLE = ("actuators/angle1", "actuators/angle2")
#: the series of actuator j (0-based) of a hand of d fingers: the T42's two above, then load3, ...


def load_series(j: int) -> str:
    return LOAD[j] if j < len(LOAD) else f"loads/load{j + 1}"


def load_predicted_series(j: int) -> str:
    return LOAD_PREDICTED[j] if j < len(LOAD_PREDICTED) else f"loads/load{j + 1}_predicted"


def command_series(j: int) -> str:
    return COMMAND[j] if j < len(COMMAND) else f"actuators/command{j + 1}"


def actuator_angle_series(j: int) -> str:
    return ACTUATOR_ANGLE[j] if j < len(ACTUATOR_ANGLE) else f"actuators/angle{j + 1}"


TRACKING_ERROR = "errors/tracking"
PREDICTION_ERROR = "errors/prediction"
ROLLOUT_ERROR = "errors/rollout"
P_FAIL = "failure/p_fail"
COMPUTE_MS = "timing/compute_ms"
EVENTS = "events"

# ---- colours (RGB)
COLOURS = {
    PALM: (90, 90, 90), FINGERS: (70, 130, 200), MARKERS: (240, 240, 240), OUTLINE: (230, 150, 40),
    HEADING: (230, 150, 40), CENTRE: (230, 150, 40), OBSTACLES: (200, 60, 60), GOAL: (60, 190, 90),
    WORKSPACE: (120, 120, 120), PLAN_PATH: (60, 190, 90), PLAN_TREE: (150, 150, 150),
    PLAN_TREE_INVALID: (200, 80, 80), TRACKED: (230, 150, 40), REFERENCE: (250, 70, 200),
    PREDICTED: (0, 200, 220), PREDICTED_PATH: (0, 200, 220), UNCERTAINTY: (0, 200, 220), ROLLOUTS: (0, 200, 220),
    DATA_PATHS: (200, 200, 120), COVERAGE: (120, 120, 220),
    LOAD[0]: (70, 130, 200), LOAD[1]: (230, 150, 40),
    LOAD_PREDICTED[0]: (150, 190, 240), LOAD_PREDICTED[1]: (250, 200, 130),
    POSITION[0]: (70, 130, 200), POSITION[1]: (230, 150, 40),
    POSITION_PREDICTED[0]: (150, 190, 240), POSITION_PREDICTED[1]: (250, 200, 130),
    POSITION_REFERENCE[0]: (250, 70, 200), POSITION_REFERENCE[1]: (200, 40, 150),
    COMMAND[0]: (70, 130, 200), COMMAND[1]: (230, 150, 40),
    ACTUATOR_ANGLE[0]: (150, 190, 240), ACTUATOR_ANGLE[1]: (250, 200, 130),
    TRACKING_ERROR: (250, 70, 200), PREDICTION_ERROR: (0, 200, 220), ROLLOUT_ERROR: (0, 150, 170),
    P_FAIL: (200, 60, 60), COMPUTE_MS: (120, 120, 120),
}

#: line radii in the hand frame, mm (fingers as wide as the links)
RADII = {
    PALM: 3.0, FINGERS: 7.0, MARKERS: 1.5, OUTLINE: 0.6, HEADING: 0.6, CENTRE: 1.2, OBSTACLES: 0.6, GOAL: 0.4,
    WORKSPACE: 0.3, PLAN_PATH: 0.6, PLAN_TREE: 0.15, PLAN_TREE_INVALID: 0.15, TRACKED: 0.6, REFERENCE: 1.5,
    PREDICTED: 1.0, PREDICTED_PATH: 0.4, UNCERTAINTY: 0.3, ROLLOUTS: 0.3, DATA_PATHS: 0.2, COVERAGE: 1.0,
}

#: series names shown in plot legends
SERIES_NAMES = {
    LOAD[0]: "load1", LOAD[1]: "load2", LOAD_PREDICTED[0]: "load1 predicted", LOAD_PREDICTED[1]: "load2 predicted",
    POSITION[0]: "x", POSITION[1]: "y", POSITION_PREDICTED[0]: "x predicted", POSITION_PREDICTED[1]: "y predicted",
    POSITION_REFERENCE[0]: "x reference", POSITION_REFERENCE[1]: "y reference",
    COMMAND[0]: "γ1", COMMAND[1]: "γ2", ACTUATOR_ANGLE[0]: "actuator 1", ACTUATOR_ANGLE[1]: "actuator 2",
    TRACKING_ERROR: "to reference (mm)", PREDICTION_ERROR: "one-step prediction (mm)",
    ROLLOUT_ERROR: "rollout (mm)", P_FAIL: "P(fail) of the action", COMPUTE_MS: "controller (ms)",
}

#: actuators 3 .. 6 of a hand of more fingers: their series' colours and names
_MORE = ((60, 170, 90), (170, 90, 200), (200, 80, 80), (120, 120, 120))
for _j, _c in enumerate(_MORE, start=2):
    _light = tuple(min(255, v + 70) for v in _c)
    COLOURS.update({load_series(_j): _c, load_predicted_series(_j): _light, command_series(_j): _c,
                    actuator_angle_series(_j): _light})
    SERIES_NAMES.update({load_series(_j): f"load{_j + 1}", load_predicted_series(_j): f"load{_j + 1} predicted",
                         command_series(_j): f"γ{_j + 1}", actuator_angle_series(_j): f"actuator {_j + 1}"})
